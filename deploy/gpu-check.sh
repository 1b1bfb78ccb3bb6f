#!/usr/bin/env bash
# The scaling model's measured figures on a machine with CUDA, in one short run:
# the learner per pair for XFeat, DISK and SuperPoint at 480x640 and 768x1024 on
# the GPU, and a 20-step `rfp train` with the learner on CUDA and the rollout actors
# on the CPUs; one JSON (default gpu-check.json). Stops at 8 minutes at the latest.
# Usage:
#   deploy/gpu-check.sh [--output FILE] [--steps 20] [--repeats 5] [--workers N]
#   deploy/gpu-check.sh --dry-run      # the same path on the CPU at 64x96 (no GPU)
# Without CUDA (and without --dry-run) it exits with status 2 and says why.
set -euo pipefail
cd "$(dirname "$0")/.."
exec timeout "${GPU_CHECK_TIMEOUT_S:-470}" "${PYTHON:-python}" -m deploy.gpu_check "$@"
