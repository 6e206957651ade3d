# Sourced by the .ci scripts: starts a real `hilt serve` (the release binary, built if missing)
# on a temporary data directory and a free port, with a fresh admin token, and stops it and
# removes the directory on exit. Extra `serve` flags come from the arguments.
# Sets: bin, data (the temporary directory), token, pid, url.
bin=target/release/hilt
[ -x "$bin" ] || cargo build --release --locked

data=$(mktemp -d)
token="ci-$(od -An -N16 -tx1 /dev/urandom | tr -d ' \n')"
HILT_ADMIN_TOKEN="$token" RAYON_NUM_THREADS=1 "$bin" serve --data-dir "$data/db" \
    --addr 127.0.0.1:0 "$@" >"$data/stdout" 2>"$data/stderr" &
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
