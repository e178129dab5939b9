#!/usr/bin/env bash
# The Python client in a project-local, git-ignored venv, installed the way a user installs it
# (`pip install ./python`: iceoryx2 and numpy from PyPI). Idempotent: reinstalls only when a
# file of the package changed. Prints the venv's python path last.
#
#   python/provision-venv.sh   # -> .cache/pyclient/bin/python
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.cache/pyclient"
py="${PYTHON:-python3}"
mkdir -p "$root/.cache"
# Tests may call this side by side: one provisions, the others wait for it.
exec 9>"$root/.cache/pyclient.lock"
flock 9
stamp="$venv/.package"
want="$(cd "$root/python" && find pyproject.toml README.md drivingagent -name '*.py' -o -name '*.toml' -o -name '*.md' | LC_ALL=C sort | xargs sha256sum | sha256sum)"
if [[ -x "$venv/bin/python" && -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then
    echo "$venv/bin/python"
    exit 0
fi
command -v "$py" >/dev/null || { echo "error: $py not found (the Python client needs Python >= 3.9 with venv)" >&2; exit 1; }
[[ -x "$venv/bin/python" ]] || "$py" -m venv "$venv" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$root/python" >&2
# The same version number with changed files: pip would keep the installed copy.
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check --force-reinstall --no-deps "$root/python" >&2
echo "$want" > "$stamp"
echo "$venv/bin/python"
