#!/usr/bin/env bash
# The benchmark suite: one command, one report.
#
#   bench/run_all.sh              # everything, full size
#   bench/run_all.sh --quick      # smaller runs (CI runs this)
#   bench/run_all.sh --only transport[,contracts]
#   bench/run_all.sh --list
#
# Builds (release), provisions ONNX Runtime, runs each benchmark and writes bench/report/:
# README.md (tables, plots, the command behind each figure) and the raw data behind them; then
# rewrites the README's generated figures block from it. --quick writes .cache/report-quick/,
# --only .cache/report-partial/ (the committed report stays the last full run's).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

# name|what it measures|expected seconds quick|expected seconds full
BENCHES=(
  "contracts|validate every shipped contract file|5|5"
  "transport|call round trip through an ORT worker vs bare iceoryx2, a Unix socket and Zenoh 1.10 (spin, blocking, adaptive)|95|180"
  "idle|CPU of a supervisor and 4 idle workers|8|15"
  "world|the reference world's baselines on the val split (open and closed loop)|15|60"
  "stack|train the reference stacks A and B on the world; their quality gradient and tool latencies (full: ~10 min of training, cached after)|90|660"
  "design|the design agent on the reference stack: gaps with evidence, candidates, probe, gate, the admitted adapters against stack A (Table 2), the scheduler on each extended stack, the base and each extended stack in closed loop (val and long-tail routes)|60|690"
  "timeline|a traced kernel-mode run drawn as a timeline (scheduler phases, inline calls, worker services, a background refresh beside the control path); what the diagnostics service and a reader cost the control path|20|230"
  "reliability|faults during a kernel-mode run (each worker role killed and hung, the supervisor killed: fallbacks, recovery, restart, leaks), a soak (memory, descriptors, threads, /dev/shm per second; 30 s quick, 10 min full) with an access check as another user, and the parsers fuzzed (10^4 quick, 10^6 full executions per target; then coverage-guided in an instrumented build)|300|1370"
  "scheduler|the scheduling agent: speed-accuracy per policy at require 2/5/8 FPS, FPS stability, invocations, the learned policy's ablation A-D, closed loop (Bench2Drive) with the learned D beside the other policies, overhead, control path with a background refresh (local, and remote over the Zenoh bridge)|200|3480"
)

quick=0
only=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --quick) quick=1 ;;
    --only) only="${2:?--only needs a name}"; shift ;;
    --only=*) only="${1#--only=}" ;;
    --list) for b in "${BENCHES[@]}"; do IFS='|' read -r n d _ _ <<<"$b"; printf '%-12s %s\n' "$n" "$d"; done; exit 0 ;;
    -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
    *) echo "error: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done

known=()
for b in "${BENCHES[@]}"; do known+=("${b%%|*}"); done
selected=()
if [[ -n "$only" ]]; then
  IFS=',' read -ra want <<<"$only"
  for w in "${want[@]}"; do
    found=0
    for k in "${known[@]}"; do [[ "$k" == "$w" ]] && found=1; done
    if [[ $found -eq 0 ]]; then
      echo "error: unknown benchmark '$w' (known: ${known[*]})" >&2
      exit 2
    fi
    selected+=("$w")
  done
else
  selected=("${known[@]}")
fi

mode=$([[ $quick -eq 1 ]] && echo quick || echo full)
total=0
for b in "${BENCHES[@]}"; do
  IFS='|' read -r n _ q f <<<"$b"
  for s in "${selected[@]}"; do [[ "$s" == "$n" ]] && total=$(( total + (quick ? q : f) )); done
done
echo "DrivingAgent benchmark suite ($mode): ${#selected[@]} benchmark(s), expected about $(( (total + 59) / 60 )) min after the build"

echo "== build (release)"
cargo build --release --locked --workspace --bins --quiet
echo "== provision ONNX Runtime"
runtime/provision-ort.sh
bin="$root/target/release"

# A full run of every benchmark writes bench/report/ (committed, except its raw data/); a quick or
# partial run writes elsewhere, so it never replaces the committed report.
report="$root/bench/report"
if [[ $quick -eq 1 ]]; then
  report="$root/.cache/report-quick"
elif [[ -n "$only" ]]; then
  report="$root/.cache/report-partial"
fi
rm -rf "$report"
mkdir -p "$report/data"

cores=$(nproc)
load_start=$(cut -d' ' -f1 /proc/loadavg)
# Whether something else used the machine: the CPU time all processes used during the run
# (/proc/stat) minus what this script's own children (the benchmarks, reaped) used. The load
# average cannot say it: the benchmarks load the machine themselves.
cpu_busy_s() { awk -v hz="$(getconf CLK_TCK)" '/^cpu / { print ($2 + $3 + $4 + $7 + $8 + $9) / hz }' /proc/stat; }
# Sets `ours`: CPU seconds of this script's reaped children. `times` must run in this shell (in a
# $(...) subshell it reports the subshell's children), so it writes a file that awk then reads.
children_cpu_s() {
  times >"$report/data/times.txt"
  ours=$(awk 'NR == 2 { s = 0; for (i = 1; i <= 2; i++) { split($i, p, /[ms]/); s += p[1] * 60 + p[2] } print s }' "$report/data/times.txt")
}
busy_start=$(cpu_busy_s)
children_cpu_s
ours_start=$ours
wall_start=$SECONDS
failed=()
sections=()

# Each bench_* runs inside `if`, where bash ignores `set -e`: every step that can fail ends in
# `|| return` so a failed step fails its benchmark instead of being skipped over.
run_bench() { # name
  local name="$1" frag="$report/$1.md" log="$report/data/$1.log"
  local t0=$SECONDS
  if "bench_$name" >"$log" 2>&1; then
    echo "   done in $(( SECONDS - t0 )) s"
  else
    echo "   FAILED after $(( SECONDS - t0 )) s; last lines of $log:" >&2
    tail -n 5 "$log" | sed 's/^/     /' >&2
    failed+=("$name")
    {
      echo "## $name"
      echo
      echo "**MISSING**: the benchmark failed, so its figures are missing (not empty). Last lines of \`bench/report/data/$name.log\`:"
      echo
      echo '```'
      tail -n 15 "$log"
      echo '```'
    } >"$frag"
  fi
  sections+=("$frag")
}

bench_contracts() {
  local frag="$report/contracts.md"
  local out
  out=$("$bin/drivingagent" validate schemas/examples 2>&1) || { echo "$out"; return 1; }
  {
    echo "## Contracts"
    echo
    echo "Every shipped contract file, validated. Command: \`drivingagent validate schemas/examples\`"
    echo
    echo '```'
    echo "$out"
    echo '```'
  } >"$frag"
  echo "$out"
}

bench_transport() {
  local args=(--out "$report" --data "$report/data")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" transport "${args[@]}"
}

bench_world() {
  local args=(--out "$report" --data "$report/data")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" world "${args[@]}"
}

bench_stack() {
  local args=(--out "$report" --data "$report/data" --cache "$root/.cache/models")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" stack "${args[@]}"
}

bench_scheduler() {
  local size=full dir="$root/.cache/reference"
  [[ $quick -eq 1 ]] && size=quick && dir="$root/.cache/reference-quick"
  echo "building the reference stack ($size) into $dir"
  "$bin/drivingagent" reference --out "$dir" --cache "$root/.cache/models" --size "$size" || return
  "$bin/drivingagent" validate "$dir" || return
  echo "measuring this machine's latency table"
  "$bin/drivingagent" profile "$dir/stack.ron" --out "$report/data/latency_cpu.ron" --runs 30 || return
  local args=(--out "$report" --data "$report/data" --stack "$dir/stack.ron")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" scheduler "${args[@]}" || return
  {
    echo
    echo "### This machine's latency table"
    echo
    echo "\`drivingagent profile $dir/stack.ron\` (one forward call per tool, 1 intra-op thread, median of 30 after 10 warm-up; written to \`bench/report/data/latency_cpu.ron\`):"
    echo
    echo "| tool | ms |"
    echo "|---|---|"
    awk -F': ' '/tool:/ { gsub(/[",]/, "", $2); t = $2 } /latency_ms:/ { gsub(/,/, "", $2); printf "| %s | %.4f |\n", t, $2 }' "$report/data/latency_cpu.ron"
  } >>"$report/scheduler.md"
}

bench_design() {
  local size=full dir="$root/.cache/reference"
  [[ $quick -eq 1 ]] && size=quick && dir="$root/.cache/reference-quick"
  echo "building the reference stack ($size) into $dir"
  "$bin/drivingagent" reference --out "$dir" --cache "$root/.cache/models" --size "$size" || return
  local args=(--out "$report" --data "$report/data" --stack "$dir/stack.ron" --cache "$root/.cache/models")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" design "${args[@]}"
}

bench_timeline() {
  local size=full dir="$root/.cache/reference"
  [[ $quick -eq 1 ]] && size=quick && dir="$root/.cache/reference-quick"
  echo "building the reference stack ($size) into $dir"
  "$bin/drivingagent" reference --out "$dir" --cache "$root/.cache/models" --size "$size" || return
  local args=(--out "$report" --data "$report/data" --stack "$dir/stack.ron")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" timeline "${args[@]}"
}

bench_reliability() {
  local size=full dir="$root/.cache/reference" minutes=10
  [[ $quick -eq 1 ]] && size=quick && dir="$root/.cache/reference-quick" && minutes=0.5
  echo "building the reference stack ($size) into $dir"
  "$bin/drivingagent" reference --out "$dir" --cache "$root/.cache/models" --size "$size" || return
  local args=(--out "$report" --data "$report/data" --stack "$dir/stack.ron" --minutes "$minutes")
  [[ $quick -eq 1 ]] && args+=(--quick)
  "$bin/drivingagent-bench" reliability "${args[@]}" || return
  local execs=1000000
  [[ $quick -eq 1 ]] && execs=10000
  "$bin/drivingagent-bench" fuzz --out "$report/data/fuzz-section" --data "$report/data" --execs "$execs" || return
  { echo; cat "$report/data/fuzz-section/fuzz.md"; } >>"$report/reliability.md"
  # The same engine guided by coverage: an instrumented build of the light parsers
  # (SanitizerCoverage on stable rustc), in its own target folder so the main build stays as is.
  local host cov_target="$root/.cache/fuzzcov-target"
  host=$(rustc -vV | sed -n 's/^host: //p')
  echo "building fuzzcov (SanitizerCoverage) for $host into $cov_target"
  RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=3 -Cllvm-args=-sanitizer-coverage-trace-pc-guard" \
    cargo build --release --locked --quiet -p drivingagent-fuzz --features sancov --bin fuzzcov \
    --target "$host" --target-dir "$cov_target" || return
  "$cov_target/$host/release/fuzzcov" --execs "$execs" --seed 1 --out "$report/data/fuzz-section/fuzzcov.md" \
    --csv "$report/data/fuzzcov.csv" --data "$report/data" || return
  { echo; cat "$report/data/fuzz-section/fuzzcov.md"; } >>"$report/reliability.md"
}

bench_idle() {
  "$bin/drivingagent-bench" idle --out "$report" --data "$report/data" --seconds "$([[ $quick -eq 1 ]] && echo 3 || echo 10)"
}

i=0
for name in "${selected[@]}"; do
  i=$(( i + 1 ))
  echo "== [$i/${#selected[@]}] $name"
  run_bench "$name"
done

load_end=$(cut -d' ' -f1 /proc/loadavg)
# Other processes' CPU, as a share of one core over the run's wall time.
children_cpu_s
other=$(awk -v b0="$busy_start" -v b1="$(cpu_busy_s)" -v o0="$ours_start" -v o1="$ours" \
  -v w="$(( SECONDS - wall_start ))" 'BEGIN { x = (b1 - b0) - (o1 - o0); if (x < 0) x = 0; printf "%.1f", (w > 0 ? 100 * x / w : 0) }')
cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ *//' || true)
governor=$(cat /sys/devices/system/cpu/cpu0/cpufreq/scaling_governor 2>/dev/null || echo "not readable")
ort=$("$bin/drivingagent" info --ort-version 2>/dev/null || echo "unknown")
commit=$(git rev-parse --short HEAD 2>/dev/null || echo "unknown")
# The report itself (written into bench/report/) and the README's generated block do not count.
dirty=$([[ -n "$(git status --porcelain -- . ':!bench/report' ':!README.md' 2>/dev/null)" ]] && echo " (with uncommitted changes)" || true)
busy=$(awk -v o="$other" 'BEGIN { print (o > 10 ? "yes" : "no") }')

{
  echo "# DrivingAgent benchmark report"
  echo
  echo "| | |"
  echo "|---|---|"
  echo "| date | $(date -u +%Y-%m-%dT%H:%M:%SZ) |"
  echo "| mode | $mode (\`bench/run_all.sh$([[ $quick -eq 1 ]] && echo ' --quick')\`) |"
  echo "| CPU | ${cpu:-unknown} |"
  echo "| cores | $cores |"
  echo "| governor | $governor |"
  echo "| ONNX Runtime | $ort |"
  echo "| commit | $commit$dirty |"
  echo "| load average (1 min) at start / end | $load_start / $load_end (the benchmarks' own load included) |"
  echo "| CPU used by other processes during the run | $other % of one core |"
  echo
  if [[ "$busy" == yes ]]; then
    echo "> **This machine was busy during the run** (other processes used $other % of one core): expect wide spreads; each table shows min–max."
    echo
  fi
  if [[ ${#failed[@]} -gt 0 ]]; then
    echo "> **Missing figures**: ${failed[*]} failed; see their sections."
    echo
  fi
  for f in "${sections[@]}"; do cat "$f"; echo; done
} >"$report/README.md"

echo "report: ${report#"$root"/}/README.md"
if [[ $quick -eq 0 && -z "$only" && ${#failed[@]} -eq 0 ]]; then
  bench/readme_figures.sh "$report" "$root/README.md"
fi
if [[ ${#failed[@]} -gt 0 ]]; then
  echo "error: benchmark(s) failed: ${failed[*]} (their figures are marked missing in the report)" >&2
  exit 1
fi
