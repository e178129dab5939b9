#!/usr/bin/env bash
# The test build (`cargo test`, tests/run.sh) and the benchmark build (`cargo build --bins`,
# bench/run_all.sh) must resolve every shared package with the same features, or a machine that
# runs both (CI does) compiles those packages, and everything above them, twice. Fails naming
# each package whose features differ; cure by asking for the dev build's features in a normal
# dependency (see the getrandom entry in bench/Cargo.toml).
set -euo pipefail
export LC_ALL=C
cd "$(dirname "${BASH_SOURCE[0]}")/.."
tree() { cargo tree --locked --workspace "$@" -f '{p}|{f}' --prefix none | sed 's/ (\*)$//' | grep -v '^|*$' | sort -u; }
# A package can appear more than once (built for the host too, as a build or proc-macro
# dependency): compare each package's set of feature lists.
group() { awk -F'|' '{ f[$1] = f[$1] " [" $2 "]" } END { for (p in f) print p "|" f[p] }' | sort; }
without=$(tree -e no-dev | group)
with=$(tree | group)
diff_out=$(join -t '|' <(echo "$without") <(echo "$with") |
  awk -F'|' '$2 != $3 { printf "  %s: without dev-dependencies%s, with%s\n", $1, $2, $3 }')
if [[ -n "$diff_out" ]]; then
  echo "error: the test and benchmark builds resolve these packages with different features:" >&2
  echo "$diff_out" >&2
  exit 1
fi
echo "the test and benchmark builds share one feature set"
