#!/usr/bin/env bash
# The fusion study (docs/experiments.md "The fusion study", issue 22): every fusion rule re-decides the trained
# libraries of the demo WITHOUT retraining (one thor2-run sweep over the fusion ablations: every stage is reused but
# the evaluation), then thor2-fusion-study writes one table (fusion_study.md / .csv / .png in the sweep folder).
# Run it after scripts/demo.sh with the same THOR2EXP_OUTPUTS (the demo's libraries and descriptor caches live
# there); it refuses (exit 2) if any job had to train. Another experiment / seeds: EXPERIMENT=... SEEDS=a,b; extra
# args go to thor2-run (use exactly the overrides the experiment was run with, or its libraries are not found).
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
out=${THOR2EXP_OUTPUTS:-outputs}
sweep="$out/fusion_study/$(date +%Y-%m-%d_%H-%M-%S)"
t0=$(date +%s)
.venv/bin/thor2-run -m "experiment=${EXPERIMENT:-demo}" "seed=${SEEDS:-2019,2020}" \
    ablation=thor2,fusion_product,fusion_calibrated,fusion_percentile,fusion_mean,fusion_per_set \
    progress=false "hydra.sweep.dir=$sweep" "$@"
.venv/bin/thor2-fusion-study "$sweep" --require-reused
echo "fusion study: $sweep ($(( $(date +%s) - t0 )) s in all)"
