#!/usr/bin/env bash
# Every test: installs what it needs (libtorch; PostgreSQL from Debian's packages for the store tests), starts a
# throw-away PostgreSQL on loopback, runs the unit, integration and doc tests, and stops the database again.
# CAC_TEST_POSTGRES_URL=postgres://... uses an existing database instead; CAC_SKIP_POSTGRES=1 skips those tests.
# Headless Chromium for the console's browser test (scripts/install-browser.sh, Debian's packages): once it is
# installed the test must run (CAC_REQUIRE_BROWSER=1); CAC_SKIP_BROWSER=1 skips the install and lets it skip.
# Then the API conformance run (scripts/api-fuzz.sh: schemathesis from PyPI; CAC_SKIP_API_FUZZ=1 skips it).
# Every step runs even when an earlier one failed (`--no-fail-fast`: one red test binary does not hide the
# others, nor the doc tests and the API run); the script exits non-zero at the end, naming each failed step.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
if [ -z "${CAC_TEST_POSTGRES_URL:-}" ] && [ "${CAC_SKIP_POSTGRES:-0}" != 1 ]; then
  PG_ROOT="$(mktemp -d /tmp/cac-pg.XXXXXX)"
  export PG_ROOT
  echo "[test] starting PostgreSQL in $PG_ROOT (scripts/start-postgres.sh)" >&2
  CAC_TEST_POSTGRES_URL="$(scripts/start-postgres.sh)"
  export CAC_TEST_POSTGRES_URL
  stop_pg() {
    local bin
    bin="$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n 1)"
    su postgres -s /bin/sh -c "$bin/pg_ctl -D $PG_ROOT/data -m fast stop" >/dev/null 2>&1 || true
    rm -rf "$PG_ROOT"
  }
  trap stop_pg EXIT
fi
if [ "${CAC_SKIP_BROWSER:-0}" != 1 ] && bash scripts/install-browser.sh; then
  export CAC_REQUIRE_BROWSER=1
fi
failed=()
echo "[test] cargo test --workspace --all-targets --no-fail-fast" >&2
cargo test --workspace --all-targets --no-fail-fast "$@" || failed+=("cargo test --workspace --all-targets")
echo "[test] cargo test --workspace --doc --no-fail-fast" >&2
cargo test --workspace --doc --no-fail-fast || failed+=("cargo test --workspace --doc")
if [ "${CAC_SKIP_API_FUZZ:-0}" != 1 ]; then
  echo "[test] scripts/api-fuzz.sh (schemathesis against both listeners)" >&2
  bash scripts/api-fuzz.sh || failed+=("scripts/api-fuzz.sh")
fi
if [ "${#failed[@]}" -gt 0 ]; then
  printf '[test] failed: %s\n' "${failed[@]}" >&2
  exit 1
fi
