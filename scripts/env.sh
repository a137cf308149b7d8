# Sourced by the project's scripts: makes sure libtorch is installed (idempotent) and exports LIBTORCH.
# protoc needs no install: the build uses the binary shipped in the protoc-bin-vendored crate.
_cac_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [ "${LIBTORCH_USE_PYTORCH:-0}" = "1" ]; then
  echo "[env] GPU path: linking the installed PyTorch (LIBTORCH_USE_PYTORCH=1)" >&2
else
  LIBTORCH="$("$_cac_root/scripts/setup-libtorch.sh")"
  export LIBTORCH
  echo "[env] LIBTORCH=$LIBTORCH" >&2
fi
