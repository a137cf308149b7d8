#!/usr/bin/env bash
# Makes sure headless Chromium and its WebDriver are installed for the console's browser test
# (tests/console_browser.rs): Debian's `chromium` and `chromium-driver`, installed with apt-get when missing
# (needs root). Exits 0 when both are there afterwards, 1 (with the reason) when they cannot be installed.
set -euo pipefail
log() { echo "[install-browser] $*" >&2; }
have() { command -v chromium >/dev/null && command -v chromedriver >/dev/null; }
if have; then
  log "found $(chromium --version 2>/dev/null || echo chromium) and $(chromedriver --version 2>/dev/null | head -c 60)"
  exit 0
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  log "chromium / chromedriver missing and cannot apt-get here: apt-get install -y chromium chromium-driver"
  exit 1
fi
log "installing chromium and chromium-driver (apt-get)"
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >&2
apt-get install -y -qq --no-install-recommends chromium chromium-driver fonts-dejavu-core >&2
have || { log "installed, but chromium / chromedriver are still not on PATH"; exit 1; }
log "installed $(chromium --version 2>/dev/null || echo chromium)"
