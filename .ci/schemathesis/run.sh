#!/usr/bin/env bash
# Schemathesis (pinned, from PyPI) against a real `hilt serve` with a token and seeded data:
# every built-in check (no 5xx, status codes, content types, response schemas, negative and
# positive data, auth...) plus hooks.py's: every 4xx/5xx is problem+json.
# Revoking tokens is left out: the stateful phase would revoke the very token it runs with (the
# listing links to it), and every later answer would be a 401; tests/api.rs covers revocation.
# One worker: with two threads, CPython 3.11 trips over its own AST recursion counter inside
# schemathesis's coverage phase ("SystemError: AST constructor recursion depth mismatch").
# Bounded: HILT_ST_MAX_EXAMPLES cases per operation and phase, HILT_ST_MAX_TIME seconds at most.
set -euo pipefail
cd "$(dirname "$0")/../.."
here=$PWD/.ci/schemathesis
venv=${HILT_ST_VENV:-$PWD/target/schemathesis-venv}
if [ ! -x "$venv/bin/schemathesis" ] || ! "$venv/bin/schemathesis" --version | grep -q 4.32.5; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q schemathesis==4.32.5
fi
# shellcheck source=../start-hilt.sh
source .ci/start-hilt.sh --max-in-flight 4096

# Seed a dataset with traces and a trained policy, so the id routes reach their handlers.
auth=(-H "Authorization: Bearer $token")
curl -sf "${auth[@]}" -H 'content-type: application/json' \
    -d '{"name":"seed","preset":"bubblesort"}' "$url/v1/datasets" >/dev/null
"$bin" gen bubblesort --traces 20 --seed 1 --no-annotation -o "$data/seed.ndjson"
curl -sf "${auth[@]}" -H 'content-type: application/x-ndjson' \
    --data-binary "@$data/seed.ndjson" "$url/v1/datasets/1/traces" >/dev/null
curl -sf "${auth[@]}" -H 'content-type: application/json' \
    -d '{"dataset_id":1,"algorithm":"bc-mlp","config":{"steps":200,"seed":1}}' "$url/v1/jobs" >/dev/null
for _ in $(seq 1 600); do
    curl -sf "${auth[@]}" "$url/v1/jobs/1" | grep -q '"status":"succeeded"' && break
    sleep 0.1
done

mkdir -p target
report=$PWD/target/schemathesis-report.txt
set +e
# Run from the temporary directory: schemathesis keeps a cache in its working directory.
(cd "$data" && SCHEMATHESIS_HOOKS=hooks PYTHONPATH="$here" "$venv/bin/schemathesis" \
    --no-color --config-file "$here/schemathesis.toml" run "$url/openapi.json" \
    -H "Authorization: Bearer $token" --checks all --exclude-operation-id revokeToken \
    --max-examples "${HILT_ST_MAX_EXAMPLES:-20}" --max-time "${HILT_ST_MAX_TIME:-150}" \
    --workers 1 --seed "${HILT_ST_SEED:-1}" --generation-database none) >"$report" 2>&1
status=$?
set -e
if [ "$status" -eq 0 ]; then tail -n 25 "$report"; else cat "$report"; fi
if grep -q '"status":500\|panicked' "$data/stderr"; then
    echo "the server logged a 500 or a panic:"; grep '"status":500\|panicked' "$data/stderr" | head
    exit 1
fi
exit "$status"
