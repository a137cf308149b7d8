#!/usr/bin/env bash
# Starts a throw-away PostgreSQL for the tests and prints its URL on stdout (logs go to stderr):
#   export CAC_TEST_POSTGRES_URL="$(scripts/start-postgres.sh)"
# Installs Debian's postgresql when missing (needs root), initialises a cluster in a temporary folder, runs it
# as the postgres user on a loopback port, and creates a database. Stop it with:
#   su postgres -c "pg_ctl -D <data dir printed on stderr> stop"
# Env: PG_PORT (default: a free port), PG_DB (default cac_test), PG_ROOT (default: a new mktemp -d folder).
set -euo pipefail

log() { echo "[start-postgres] $*" >&2; }

find_bin() {
  ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V | tail -n 1
}

BIN="$(find_bin || true)"
if [ -z "$BIN" ] || [ ! -x "$BIN/initdb" ]; then
  if [ "$(id -u)" != 0 ]; then
    log "postgresql is not installed and this is not root; install it with: apt-get install -y postgresql"
    exit 1
  fi
  log "installing postgresql (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >&2
  apt-get install -y -qq postgresql >&2
  BIN="$(find_bin)"
fi
log "using $BIN"

PG_USER=postgres
as_pg() {
  if [ "$(id -un)" = "$PG_USER" ]; then "$@"; else su "$PG_USER" -s /bin/sh -c "$(printf '%q ' "$@")"; fi
}

ROOT="${PG_ROOT:-$(mktemp -d /tmp/cac-pg.XXXXXX)}"
DATA="$ROOT/data"
mkdir -p "$ROOT"
chown "$PG_USER" "$ROOT"
chmod 700 "$ROOT"

PORT="${PG_PORT:-}"
if [ -z "$PORT" ]; then
  PORT="$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()')"
fi
DB="${PG_DB:-cac_test}"
PASSWORD="cac-test-$(od -An -N6 -tx1 /dev/urandom | tr -d ' \n')"

if [ ! -f "$DATA/PG_VERSION" ]; then
  log "initdb $DATA"
  pwfile="$ROOT/pw"
  printf '%s\n' "$PASSWORD" > "$pwfile"
  chown "$PG_USER" "$pwfile"
  as_pg "$BIN/initdb" -D "$DATA" -U cac --pwfile="$pwfile" -A scram-sha-256 --no-instructions >&2
  rm -f "$pwfile"
  printf '%s\n' "$PASSWORD" > "$ROOT/password"
  chown "$PG_USER" "$ROOT/password"
  chmod 600 "$ROOT/password"
fi
PASSWORD="$(cat "$ROOT/password")"

log "starting on 127.0.0.1:$PORT (data $DATA, log $ROOT/postgres.log)"
as_pg "$BIN/pg_ctl" -D "$DATA" -l "$ROOT/postgres.log" -w -t 30 \
  -o "-c listen_addresses=127.0.0.1 -p $PORT -k $ROOT -c fsync=off -c synchronous_commit=off" start >&2

export PGPASSWORD="$PASSWORD"
if ! "$BIN/psql" -h 127.0.0.1 -p "$PORT" -U cac -d postgres -tAc "SELECT 1 FROM pg_database WHERE datname = '$DB'" | grep -q 1; then
  "$BIN/createdb" -h 127.0.0.1 -p "$PORT" -U cac "$DB"
fi
log "ready; stop with: su $PG_USER -s /bin/sh -c '$BIN/pg_ctl -D $DATA stop'"
echo "postgres://cac:$PASSWORD@127.0.0.1:$PORT/$DB"
