#!/usr/bin/env bash
# Measure a GPU machine in about ten minutes: device, tools/bench.py at 12M (eager and compiled,
# fp32 and bf16, R2 and the decoder), a short walker_walk run with the defaults and its resume,
# and the projected wall-clock of a paper run. Writes gpu_check/report.json and summary.txt.
#   bash tools/gpu_check.sh            # on a GPU machine
#   bash tools/gpu_check.sh --quick    # the same steps at the debug size on the CPU
set -euo pipefail
cd "$(dirname "$0")/.."
exec python tools/gpu_check.py "$@"
