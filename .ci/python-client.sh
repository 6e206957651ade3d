#!/usr/bin/env bash
# The Python client package (clients/python): installed with pip into a fresh virtualenv,
# then its tests (standard-library unittest, no test dependency) against a real `hilt serve`
# on a temporary data directory and a free port, with a fresh admin token.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=start-hilt.sh
source .ci/start-hilt.sh

python3 -m venv "$data/venv"
"$data/venv/bin/pip" install -q ./clients/python
# From the tests' directory's parent, so that `hilt_client` is the installed package.
root=$PWD
(cd clients/python && HILT_SERVER="$url" HILT_TOKEN="$token" HILT_BIN="$root/$bin" \
    "$data/venv/bin/python" -m unittest discover -s tests -t . -v) || {
    echo "the Python client's tests failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
