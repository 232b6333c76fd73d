#!/usr/bin/env bash
# Set everything up, then run the `demo` experiment (conf/experiment/demo.yaml) for two seeds end to end and print
# the aggregated tables: colour network, renders, descriptors, the M1 / M2 libraries on THOR's training schedule
# (every model's convergence reported), a tiny RGB-D ViT, THOR / M2 only / THOR2 / ViT as the paper's Table II.
#   bash scripts/demo.sh            # the demo: ~35-45 minutes on 2 cores, setup included
#   bash scripts/demo.sh --quick    # experiment=demo_quick: ~7 minutes, UNCONVERGED models (a look at the stages)
# Other extra args go to thor2-run.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
experiment=demo
if [ "${1:-}" = "--quick" ]; then experiment=demo_quick; shift; fi
bash scripts/setup.sh
# one torch thread per process: two threads that wait for each other on a busy machine were measured 25x slower
# (docs/models.md); training runs two processes (train_stage.jobs=2), render / descriptor stages `workers` processes.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
out=${THOR2EXP_OUTPUTS:-outputs}
sweep="$out/${experiment}_multirun/$(date +%Y-%m-%d_%H-%M-%S)"
if [ "$experiment" = demo ]; then
    echo "thor2 demo: REDUCED DATA, THOR's training schedule: 40 views per object at 400x300 (THOR: 2376 at 800x600),"
    echo "            18 scene frames; every model trains as THOR (batch 32, 100 epochs, lr 1e-2 -> 1e-3 after epoch 50)."
else
    echo "thor2 demo --quick: UNCONVERGED models (10 epochs of batch 64, not THOR's schedule): a look at every stage,"
    echo "            not results. bash scripts/demo.sh (without --quick) trains on THOR's schedule."
fi
echo "            The ViT row is a TINY ViT briefly trained from random weights (4 blocks, 48 px crops, 8 epochs),"
echo "            NOT the paper's pretrained ViT-B/16; its numbers are not comparable to the paper's ViT rows."
.venv/bin/thor2-run -m "experiment=$experiment" seed=2019,2020 "hydra.sweep.dir=$sweep" "$@"
.venv/bin/thor2-aggregate "$sweep"
echo "thor2 demo ($experiment): run folders, figures and tables in $sweep ($(( $(date +%s) - t0 )) s in all)"
