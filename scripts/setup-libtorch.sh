#!/usr/bin/env bash
# Installs the CPU libtorch 2.13.0 that tch 0.26.0 links against, taken from PyPI wheels, into a cache
# outside the repo. Idempotent: a complete folder is reused. Prints the folder on its last line.
set -euo pipefail

TORCH_VERSION=2.13.0
DEST="${CAC_LIBTORCH_DIR:-$HOME/.cache/cac-serve/libtorch-$TORCH_VERSION}"
WHEELS="${CAC_WHEEL_CACHE:-$HOME/.cache/cac-serve/wheels}"

log() { printf '[setup-libtorch] %s\n' "$*" >&2; }

if [ -f "$DEST/build-version" ] && [ -f "$DEST/lib/libtorch_cpu.so" ] && [ -f "$DEST/lib/libtorch.a" ]; then
  log "reusing $DEST"
  echo "$DEST"
  exit 0
fi

mkdir -p "$WHEELS"
PY="${PYTHON:-python3}"
log "downloading torch==$TORCH_VERSION and the two CUDA runtime wheels it names (about 540 MB) into $WHEELS"
"$PY" -m pip download --quiet --no-deps --only-binary=:all: --dest "$WHEELS" \
  "torch==$TORCH_VERSION" nvidia-cuda-runtime==13.0.96 nvidia-cuda-cupti==13.0.85 >&2

# pip verifies each wheel's sha256 against the index while downloading; check the archives again here so a
# truncated or tampered file in the cache is caught before extraction.
log "verifying wheel archives"
"$PY" - "$WHEELS" "$TORCH_VERSION" >&2 <<'PYEOF'
import sys, glob, zipfile, hashlib
wheels, ver = sys.argv[1], sys.argv[2]
# Pinned digests of the wheels this project was verified with (CPython 3.11, x86_64). pip already checks the
# index's digest on download; these catch a cache that was altered afterwards.
PINNED = {
    "torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl": "60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7",
    "nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl": "7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548",
    "nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl": "4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8",
}
pats = [f"torch-{ver}-*.whl", "nvidia_cuda_runtime-13.0.96-*.whl", "nvidia_cuda_cupti-13.0.85-*.whl"]
for pat in pats:
    found = sorted(glob.glob(f"{wheels}/{pat}"))
    if not found:
        sys.exit(f"missing wheel {pat}")
    path = found[-1]
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    name = path.split("/")[-1]
    if name in PINNED and PINNED[name] != digest:
        sys.exit(f"sha256 mismatch for {name}: {digest} (expected {PINNED[name]}); delete it and rerun")
    if name not in PINNED:
        print(f"  note: {name} has no pinned digest (other Python or platform); relying on pip's index check")
    z = zipfile.ZipFile(path)
    bad = z.testzip()
    if bad:
        sys.exit(f"corrupt member {bad} in {path}")
    print(f"  {name} sha256={digest} ok")
PYEOF

TMP="$(mktemp -d "${DEST}.tmp.XXXX")"
trap 'rm -rf "$TMP"' EXIT
mkdir -p "$TMP/lib" "$TMP/include"
TORCH_WHL="$(ls "$WHEELS"/torch-"$TORCH_VERSION"-*.whl | tail -n1)"
log "extracting headers and CPU libraries from $(basename "$TORCH_WHL")"
"$PY" - "$TORCH_WHL" "$TMP" "$WHEELS" >&2 <<'PYEOF'
import sys, zipfile, glob, os, shutil
whl, out, wheels = sys.argv[1], sys.argv[2], sys.argv[3]
want_libs = {"libtorch_cpu.so", "libc10.so", "libgomp.so.1"}
with zipfile.ZipFile(whl) as z:
    for name in z.namelist():
        if name.startswith("torch/include/") and not name.endswith("/"):
            dst = os.path.join(out, "include", name[len("torch/include/"):])
        elif name.startswith("torch/lib/") and os.path.basename(name) in want_libs:
            dst = os.path.join(out, "lib", os.path.basename(name))
        else:
            continue
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        with z.open(name) as src, open(dst, "wb") as f:
            shutil.copyfileobj(src, f)
for pat, lib in [("nvidia_cuda_runtime-*.whl", "libcudart.so.13"), ("nvidia_cuda_cupti-*.whl", "libcupti.so.13")]:
    w = sorted(glob.glob(os.path.join(wheels, pat)))[-1]
    with zipfile.ZipFile(w) as z:
        with z.open(f"nvidia/cu13/lib/{lib}") as src, open(os.path.join(out, "lib", lib), "wb") as f:
            shutil.copyfileobj(src, f)
missing = [l for l in want_libs | {"libcudart.so.13", "libcupti.so.13"} if not os.path.exists(os.path.join(out, "lib", l))]
if missing:
    sys.exit(f"libraries missing from the wheels: {missing}")
PYEOF
# tch's build links -ltorch; the wheel's real libtorch.so drags in the CUDA stack, so an empty archive stands in.
ar rc "$TMP/lib/libtorch.a"
echo "$TORCH_VERSION" > "$TMP/build-version"
rm -rf "$DEST"
mv "$TMP" "$DEST"
trap - EXIT
log "installed $(du -sh "$DEST" | cut -f1) into $DEST"
echo "$DEST"
