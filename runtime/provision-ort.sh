#!/usr/bin/env bash
# Fetch the ONNX Runtime shared library from the pinned PyPI `onnxruntime` wheel and unpack it
# into a project-local, git-ignored folder. Idempotent: a second run with the library already in
# place does nothing. The runtime looks for the library here (or at $ORT_DYLIB_PATH).
#
#   runtime/provision-ort.sh            # -> .cache/onnxruntime/<version>/libonnxruntime.so
#   ORT_VERSION=1.31.1 runtime/provision-ort.sh
set -euo pipefail

ORT_VERSION="${ORT_VERSION:-1.32.0}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/.cache/onnxruntime/$ORT_VERSION"
lib="$dest/libonnxruntime.so"

if [[ -f "$lib" && -f "$dest/VERSION" && "$(cat "$dest/VERSION")" == "$ORT_VERSION" ]]; then
    echo "onnxruntime $ORT_VERSION already provisioned at $lib"
    exit 0
fi

py="${PYTHON:-python3}"
command -v "$py" >/dev/null || { echo "error: $py not found; ONNX Runtime is provisioned from its PyPI wheel with pip" >&2; exit 1; }

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
echo "fetching onnxruntime==$ORT_VERSION wheel from PyPI ..."
"$py" -m pip download --quiet --no-deps --only-binary=:all: --dest "$tmp" "onnxruntime==$ORT_VERSION"
wheel="$(ls "$tmp"/onnxruntime-"$ORT_VERSION"-*.whl | head -n 1)"
[[ -f "$wheel" ]] || { echo "error: pip gave no onnxruntime $ORT_VERSION wheel" >&2; exit 1; }

mkdir -p "$dest"
# Unpack with Python's zipfile so the script does not need `unzip` on the machine.
"$py" - "$wheel" "$dest" <<'PY'
import sys, zipfile, os, shutil
wheel, dest = sys.argv[1], sys.argv[2]
found = []
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        base = os.path.basename(name)
        if name.startswith("onnxruntime/capi/") and base.startswith("libonnxruntime") and ".so" in base:
            with z.open(name) as src, open(os.path.join(dest, base), "wb") as dst:
                shutil.copyfileobj(src, dst)
            found.append(base)
if not any(b.startswith("libonnxruntime.so") for b in found):
    sys.exit("error: the wheel holds no onnxruntime/capi/libonnxruntime.so*")
print("unpacked:", " ".join(sorted(found)))
PY
# The wheel names the library with its full version; give it the plain name the runtime loads.
full="$(ls "$dest"/libonnxruntime.so.* 2>/dev/null | grep -v providers | head -n 1)"
[[ -n "$full" ]] || { echo "error: no libonnxruntime.so.<version> in the wheel" >&2; exit 1; }
ln -sf "$(basename "$full")" "$lib"
echo "$ORT_VERSION" >"$dest/VERSION"
echo "onnxruntime $ORT_VERSION provisioned at $lib"
