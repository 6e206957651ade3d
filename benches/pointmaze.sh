#!/usr/bin/env bash
# The PointMaze benchmark in one command (README "PointMaze: continuous control from Minari
# demonstrations"): a virtualenv with the Python client's pinned pointmaze extra
# (target/pointmaze-venv), a fresh `hilt serve` (the release build; built if missing) on a
# temporary data directory, then `python -m hilt_client.bench.pointmaze` with this script's
# arguments (default: the README's run, writing results/pointmaze.csv and results/pointmaze.svg;
# --smoke for the seconds-long check).
set -euo pipefail
cd "$(dirname "$0")/.."
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
venv=target/pointmaze-venv
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/pip" install -q -c clients/python/constraints.txt "./clients/python[pointmaze]"
args=("$@")
set --  # start-hilt.sh hands its arguments to `hilt serve`
# shellcheck source=../.ci/start-hilt.sh
source .ci/start-hilt.sh
HILT_SERVER="$url" HILT_TOKEN="$token" "$venv/bin/python" -m hilt_client.bench.pointmaze \
    --minari-dir "target/pointmaze-minari" "${args[@]}"
