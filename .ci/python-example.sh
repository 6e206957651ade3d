#!/usr/bin/env bash
# The README's Python example (examples/python/bubblesort_loop.py, standard library only)
# against a real `hilt serve` on a temporary data directory and a free port. Fails when the
# script does (a refused request, a job that does not succeed).
set -euo pipefail
cd "$(dirname "$0")/.."
bin=target/release/hilt
[ -x "$bin" ] || cargo build --release --locked

data=$(mktemp -d)
token="py-$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')"
HILT_ADMIN_TOKEN="$token" RAYON_NUM_THREADS=1 "$bin" serve --data-dir "$data/db" \
    --addr 127.0.0.1:0 >"$data/stdout" 2>"$data/stderr" &
pid=$!
cleanup() {
    kill "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
    rm -rf "$data"
}
trap cleanup EXIT
url=
for _ in $(seq 1 300); do
    url=$(sed -n 's/^hilt listening on //p' "$data/stdout")
    [ -n "$url" ] && break
    kill -0 "$pid" 2>/dev/null || { cat "$data/stderr"; exit 1; }
    sleep 0.1
done
[ -n "$url" ] || { echo "hilt did not start"; cat "$data/stderr"; exit 1; }

HILT_SERVER="$url" HILT_TOKEN="$token" python3 examples/python/bubblesort_loop.py || {
    echo "the Python example failed; the server's log:"
    tail -n 50 "$data/stderr"
    exit 1
}
