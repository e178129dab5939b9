#!/usr/bin/env bash
# The whole test suite on a fresh machine: provisions ONNX Runtime, the reference venv and the
# Python client's venv (idempotent), then runs every
# test of the workspace. Extra arguments go to `cargo test` (e.g. `tests/run.sh -p drivingagent-schemas`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
runtime/provision-ort.sh
# The Python reference implementations the differential tests compare against (OpenCV,
# skimage, the nuScenes devkit), in a git-ignored venv; idempotent.
tests/reference/provision-venv.sh >/dev/null
# The shipped Python client (`pip install ./python`), in its own git-ignored venv; idempotent.
python/provision-venv.sh >/dev/null
if [[ $# -eq 0 ]]; then set -- --workspace; fi
exec cargo test --locked "$@"
