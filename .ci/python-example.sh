#!/usr/bin/env bash
# The README's Python example (examples/python/bubblesort_loop.py, standard library only)
# against a real `hilt serve` on a temporary data directory and a free port. Fails when the
# script does (a refused request, a job that does not succeed).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=start-hilt.sh
source .ci/start-hilt.sh

HILT_SERVER="$url" HILT_TOKEN="$token" python3 examples/python/bubblesort_loop.py || {
    echo "the Python example failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
