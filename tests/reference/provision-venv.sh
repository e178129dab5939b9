#!/usr/bin/env bash
# The Python reference implementations the differential tests compare against, in a
# project-local, git-ignored venv: OpenCV (`cv2.fillPoly`), scikit-image (`skimage.draw.polygon`)
# and NumPy for VAD's planning metric, and the official nuScenes devkit. Idempotent: with the
# pinned versions already installed it does nothing. Prints the venv's python path last.
#
#   tests/reference/provision-venv.sh   # -> .cache/pyref/bin/python
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="$root/.cache/pyref"
reqs="$root/tests/reference/requirements.txt"
stamp="$venv/.requirements"
py="${PYTHON:-python3}"
# Tests call this concurrently: one provisions, the others wait for it.
mkdir -p "$root/.cache"
exec 9>"$root/.cache/pyref.lock"
flock 9
if [[ -x "$venv/bin/python" && -f "$stamp" ]] && cmp -s "$reqs" "$stamp"; then
    echo "$venv/bin/python"
    exit 0
fi
command -v "$py" >/dev/null || { echo "error: $py not found (the reference checks need Python 3 with venv)" >&2; exit 1; }
"$py" -m venv "$venv" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$reqs" >&2
cp "$reqs" "$stamp"
echo "$venv/bin/python"
