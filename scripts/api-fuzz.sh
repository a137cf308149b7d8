#!/usr/bin/env bash
# Property-based API conformance (schemathesis, from PyPI) against a real cac-server on loopback: every
# operation of the served /openapi.json on the listener that serves it (public routes on the HTTP
# listener, `x-listener: admin` routes on the admin one), with every check: no 5xx, status codes, content
# types and bodies as documented, schema-valid requests accepted and invalid ones refused. Bounded by
# CAC_FUZZ_EXAMPLES per operation (default 40) and a fixed seed (CAC_FUZZ_SEED), so a failure reproduces.
# Run by scripts/test.sh after the Rust tests; CAC_SKIP_API_FUZZ=1 skips it.
# Usage: scripts/api-fuzz.sh [PATH/TO/cac-server]   (default: target/debug/cac-server, built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
VERSION=4.32.5
VENV="${CAC_CACHE:-$HOME/.cache/cac-serve}/schemathesis-$VERSION"
EXAMPLES="${CAC_FUZZ_EXAMPLES:-40}"
SEED="${CAC_FUZZ_SEED:-20261216}"
SERVER="${1:-target/debug/cac-server}"
step() { printf '[api-fuzz %s] %s\n' "$(date +%T)" "$*" >&2; }

if [ ! -x "$VENV/bin/schemathesis" ]; then
  step "installing schemathesis $VERSION into $VENV"
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "schemathesis==$VERSION"
fi
[ -x "$SERVER" ] || cargo build --bin cac-server
WORK="$(mktemp -d /tmp/cac-api-fuzz.XXXXXX)"
mkdir -p "$WORK/models"
cp -r models/default "$WORK/models/default"
ADMIN_TOKEN="fuzz-admin-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
INGEST_TOKEN="fuzz-ingest-$(head -c 12 /dev/urandom | od -An -tx1 | tr -d ' \n')"
pick_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
HTTP_PORT=$(pick_port) GRPC_PORT=$(pick_port) ADMIN_PORT=$(pick_port)
step "cac-server ($SERVER) on 127.0.0.1:$HTTP_PORT, admin :$ADMIN_PORT"
CAC_ADMIN_TOKEN="$ADMIN_TOKEN" CAC_INGEST_TOKEN="$INGEST_TOKEN" timeout 900 "$SERVER" \
  --model "$WORK/models/default" --model-dir "$WORK/models" --database-url "sqlite://$WORK/traffic.sqlite" \
  --http-addr "127.0.0.1:$HTTP_PORT" --grpc-addr "127.0.0.1:$GRPC_PORT" --admin-addr "127.0.0.1:$ADMIN_PORT" \
  --no-snapshot-file --shutdown-drain-secs 0 > "$WORK/server.log" 2>&1 &
PID=$!
cleanup() { kill "$PID" 2>/dev/null || true; wait "$PID" 2>/dev/null || true; rm -rf "$WORK"; }
trap cleanup EXIT
# A debug build seeds the empty store with the model's 1.19 M-row profile before it listens (~40 s here).
for _ in $(seq 1500); do curl -sf "http://127.0.0.1:$HTTP_PORT/readyz" >/dev/null 2>&1 && break; sleep 0.2; done
curl -sf "http://127.0.0.1:$HTTP_PORT/readyz" >/dev/null || { cat "$WORK/server.log" >&2; exit 1; }
curl -sf "http://127.0.0.1:$HTTP_PORT/openapi.json" > "$WORK/openapi.json"

fuzz() { # listener-url token path-regex-flag regex
  (cd "$WORK" && "$VENV/bin/schemathesis" --config-file "$OLDPWD/scripts/api-fuzz.toml" run openapi.json \
    --url "$1" -H "Authorization: Bearer $2" "$3" "$4" --max-examples "$EXAMPLES" \
    --seed "$SEED" --workers 1 --no-color --request-timeout 10) | cut -c1-600
}
status=0
step "public listener: every operation but the admin ones"
fuzz "http://127.0.0.1:$HTTP_PORT" "$INGEST_TOKEN" --exclude-path-regex '^/admin/' || status=1
step "admin listener: the admin operations"
fuzz "http://127.0.0.1:$ADMIN_PORT" "$ADMIN_TOKEN" --include-path-regex '^/admin/' || status=1
kill -0 "$PID" 2>/dev/null || { echo "the server died under the fuzzer:" >&2; cat "$WORK/server.log" >&2; exit 1; }
[ "$status" = 0 ] || { echo "schemathesis found failures (above); server log: $WORK/server.log" >&2; trap - EXIT; kill "$PID"; exit 1; }
step "passed"
