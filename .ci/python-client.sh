#!/usr/bin/env bash
# The Python client package (clients/python): installed with pip into a fresh virtualenv with
# its minari and pointmaze extras (Minari, Gymnasium, Gymnasium-Robotics, MuJoCo, every version
# pinned by clients/python/constraints.txt; ~45 s on this 2-core machine, cold or warm pip
# cache: unpacking jaxlib, mujoco and scipy is most of it), then its tests (standard-library
# unittest) against a real `hilt serve` on a temporary data directory and a free port, with a
# fresh admin token (HILT_DATA_DIR: that directory, whose SQLite database the hg-DAgger/Q test
# reads to check the experience the server stored).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=start-hilt.sh
source .ci/start-hilt.sh

python3 -m venv "$data/venv"
"$data/venv/bin/pip" install -q -c clients/python/constraints.txt "./clients/python[pointmaze]"
# From the tests' directory's parent, so that `hilt_client` is the installed package.
# HILT_REQUIRE_MINARI: the Minari tests must run here, not skip.
root=$PWD
(cd clients/python && HILT_SERVER="$url" HILT_TOKEN="$token" HILT_BIN="$root/$bin" \
    HILT_DATA_DIR="$data/db" HILT_REQUIRE_MINARI=1 \
    "$data/venv/bin/python" -m unittest discover -s tests -t . -v) || {
    echo "the Python client's tests failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
# The PointMaze benchmark's smoke version (README "PointMaze"), ~20 s: the teacher recorded by
# Minari's DataCollector, imported, each method trained a few traces and rolled out over the
# step API, with the nine discrete moves and with the continuous force.
(cd clients/python && HILT_SERVER="$url" HILT_TOKEN="$token" "$data/venv/bin/python" \
    -m hilt_client.bench.pointmaze --smoke --actions discrete --out "$data/pointmaze" \
    --minari-dir "$data/minari" &&
    HILT_SERVER="$url" HILT_TOKEN="$token" "$data/venv/bin/python" \
    -m hilt_client.bench.pointmaze --smoke --out "$data/pointmaze-c" --minari-dir "$data/minari") || {
    echo "the PointMaze smoke run failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
