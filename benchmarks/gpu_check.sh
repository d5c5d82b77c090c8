#!/usr/bin/env bash
# The prepared accelerator check (benchmarks/gpu_check.py): query, training and loader
# throughput, one JSON summary on the last line. `--small` (or HIACC_GPU_CHECK_SMALL=1): the CPU
# test's reduced sizes. PYTHON picks the interpreter (default: python3).
set -euo pipefail
cd "$(dirname "$0")/.."
exec "${PYTHON:-python3}" benchmarks/gpu_check.py "$@"
