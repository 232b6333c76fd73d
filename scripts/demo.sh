#!/usr/bin/env bash
# Set everything up, then run the `demo` experiment (conf/experiment/demo.yaml) for two seeds end to end and print
# the aggregated table: colour network, renders, descriptors, the M1 / M2 libraries, THOR / M2 only / THOR2 per
# occlusion level and on the same-shape / different-colour groups. Extra args go to thor2-run.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
bash scripts/setup.sh
# one torch thread per process: two threads that wait for each other on a busy machine were measured 25x slower
# (docs/models.md); the render and descriptor stages use `workers` processes instead.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
out=${THOR2EXP_OUTPUTS:-outputs}
sweep="$out/demo_multirun/$(date +%Y-%m-%d_%H-%M-%S)"
echo "thor2 demo: a REDUCED recipe (coarse view sphere: 40 views per object at 400x300, 10 epochs, 18 scene frames);"
echo "            THOR's recipe is 2376 views per object at 800x600 and 100 epochs. Numbers are not the paper's."
echo "            The ViT row is a TINY ViT briefly trained from random weights (4 blocks, 48 px crops, 8 epochs),"
echo "            NOT the paper's pretrained ViT-B/16; its numbers are not comparable to the paper's ViT rows."
.venv/bin/thor2-run -m experiment=demo seed=2019,2020 "hydra.sweep.dir=$sweep" "$@"
.venv/bin/thor2-aggregate "$sweep"
echo "thor2 demo: REDUCED recipe; run folders, figures and tables in $sweep ($(( $(date +%s) - t0 )) s in all)"
