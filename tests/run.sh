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
# Release: the benchmark suite builds the same profile, so a machine that runs both (CI does)
# compiles the dependencies once; and the tests that train (the design agent's, the stacks')
# run at the speed they are meant to. The workspace's code has no debug-only checks to lose
# (no debug_assert on a path a test relies on; the fuzzers run release builds too).
exec cargo test --locked --release "$@"
