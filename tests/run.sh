#!/usr/bin/env bash
# The whole test suite on a fresh machine: provisions ONNX Runtime, the reference venv and the
# Python client's venv (idempotent), then runs every
# test of the workspace. Extra arguments go to `cargo test` (e.g. `tests/run.sh -p drivingagent-schemas`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
runtime/provision-ort.sh
if [[ $# -eq 0 ]]; then set -- --workspace; fi
# The Python reference implementations the differential tests compare against (OpenCV,
# skimage, the nuScenes devkit), and the shipped Python client (`pip install ./python`), each
# in a git-ignored venv; idempotent. On a fresh machine pip fetches and unpacks for ~1.5 min
# while cargo compiles, so they provision beside the build instead of before it.
(tests/reference/provision-venv.sh >/dev/null && python/provision-venv.sh >/dev/null) &
venvs=$!
built=0
cargo test --locked --release --no-run "$@" || built=$?
venv_rc=0
wait "$venvs" || venv_rc=$?
[[ $built -eq 0 ]] || exit "$built"
if [[ $venv_rc -ne 0 ]]; then
  echo "tests/run.sh: provisioning the Python venvs failed (exit $venv_rc; pip's message is above)" >&2
  exit "$venv_rc"
fi
# Release: the benchmark suite builds the same profile, so a machine that runs both (CI does)
# compiles the dependencies once; and the tests that train (the design agent's, the stacks')
# run at the speed they are meant to. The workspace's code has no debug-only checks to lose
# (no debug_assert on a path a test relies on; the fuzzers run release builds too).
exec cargo test --locked --release "$@"
