#!/usr/bin/env bash
# Set everything up, then run the test suite. Extra args go to pytest.
#   bash scripts/test.sh            # the default suite: fast, hermetic, the slow tests excluded (< 10 min on 2 cores)
#   bash scripts/test.sh --all      # everything, the slow tests too (what CI runs); THOR2EXP_TESTS=all does the same
set -euo pipefail
cd "$(dirname "$0")/.."
select=()
if [ "${1:-}" = "--all" ]; then shift; select=(-m "slow or not slow"); fi
if [ "${THOR2EXP_TESTS:-}" = "all" ]; then select=(-m "slow or not slow"); fi
bash scripts/setup.sh
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
set +e
.venv/bin/python -m pytest -q "${select[@]}" "$@"
rc=$?
set -e
# pytest exit code 5 = "no tests collected": treat as failure so an empty suite cannot pass silently.
if [ $rc -eq 5 ]; then echo "no tests were collected" >&2; exit 1; fi
exit $rc
