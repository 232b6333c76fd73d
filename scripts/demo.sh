#!/usr/bin/env bash
# Set everything up, then run the main job end to end on the embedded default data (made by the project itself).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
.venv/bin/thor2-main "$@"
