#!/usr/bin/env bash
# The README's Python example (examples/python/bubblesort_loop.py, on the hilt_client package
# installed with pip as the README says) against a real `hilt serve` on a temporary data dir
# and a free port. Fails when the script does: a refused request, a job that does not
# succeed, a trained policy matching the teacher on fewer than 80% of 50 episodes, or a
# hg-DAgger round whose expert cost the server counts otherwise than the client.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=start-hilt.sh
source .ci/start-hilt.sh

python3 -m venv "$data/venv"
"$data/venv/bin/pip" install -q ./clients/python
HILT_SERVER="$url" HILT_TOKEN="$token" "$data/venv/bin/python" examples/python/bubblesort_loop.py \
    --min-exact 0.8 || {
    echo "the Python example failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
