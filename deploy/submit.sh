#!/usr/bin/env bash
# Submit a training job to a Ray cluster that runs with token authentication.
# Usage:
#   RAY_ADDRESS=http://HEAD:8265 RAY_AUTH_TOKEN_PATH=~/.ray/rfp-cluster.token \
#     deploy/submit.sh [--no-wait] [rfp train flags]
#   (default flags: --config deploy/configs/cluster.yaml; --no-wait returns once the
#   job is submitted, as `ray job submit --no-wait`)
# The token is the cluster's (deploy/README.md: one token made once, on every node);
# RAY_AUTH_TOKEN or ~/.ray/auth_token work too, as for any Ray client.
# Dependencies come from the cluster's image or venv (no runtime_env pip); only the
# working directory is shipped. No secret travels with the job: the job's runtime
# environment and entrypoint are shown to anyone who can list jobs (`ray job list`),
# so WANDB_API_KEY is read on the head node itself (its environment, or the file
# that wandb.api_key_file names), never passed from here.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${RAY_ADDRESS:?set RAY_ADDRESS to the cluster dashboard, e.g. http://127.0.0.1:8265}"
if [ -z "${RAY_AUTH_TOKEN:-}" ] && [ -z "${RAY_AUTH_TOKEN_PATH:-}" ] \
  && [ ! -s "${HOME}/.ray/auth_token" ]; then
  echo "submit.sh: no Ray token: set RAY_AUTH_TOKEN_PATH to a file holding the" \
    "cluster's token (run 'ray get-auth-token' on the head node)" >&2
  exit 2
fi
export RAY_AUTH_MODE=token
submit_flags=()
if [ "${1:-}" = "--no-wait" ]; then
  submit_flags+=(--no-wait)
  shift
fi
args=("$@")
[ ${#args[@]} -eq 0 ] && args=(--config deploy/configs/cluster.yaml)
# The key, if this shell has one, stays in this shell.
exec env -u WANDB_API_KEY ray job submit --address "$RAY_ADDRESS" --working-dir . \
  "${submit_flags[@]}" -- python -m learner train "${args[@]}"
