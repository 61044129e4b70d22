#!/usr/bin/env bash
# Issue 13, goal 7: the tests and the benches on a hardware GPU adapter (Vulkan, Metal, DX12), in
# under 10 minutes on a machine with a few cores, everything written to one results folder.
#
#   benches/gpu-check.sh [--backend NAME] [--adapter NAME] [--out DIR] [--budget SECONDS]
#                        [--tests all|none|LIST] [--benches default|none|LIST] [--allow-software] [--plan]
#
#   --backend NAME    vulkan, metal, dx12 or gl      default: the backend of the adapter `d2vla info` picks
#   --adapter NAME    a substring of the adapter's name (WGPU_ADAPTER_NAME)   default: the one `info` picks
#   --out DIR         results folder                 default $OUT, else /tmp/d2vla-gpu-check-<date>
#   --budget SECONDS  wall-clock budget for the whole script (build included)          default 570
#   --tests LIST      test targets (`cargo test --test X`, comma list), `all` (every suite and unit test
#                     of the workspace, no doc tests) or `none`                         default all
#   --benches LIST    kernel benches (`cargo bench --bench X`, comma list), `default` or `none`
#                     default: gemm,attention,mha,norm,softmax,elementwise,patch,kv_residual,score,select,embed,time,resize,model,episode
#   --allow-software  run on a software adapter (lavapipe, llvmpipe) anyway: a dry run of this script on a
#                     machine without a GPU. Without it, no hardware adapter is an error (exit 3).
#   --plan            print the plan (the commands) and stop before building
#
# Steps, each with its log in the results folder and its time and exit status in summary.txt:
#   build (tests and benches in the release profile, so they share one build of the dependencies) →
#   adapters (`d2vla info`) → tests on the adapter → kernel benches at the pi05 shapes → `d2vla bench
#   --preset mid` → the openpi-config bench (openpi_tiny, f32 and bf16 weights).
# The chosen adapter is pinned for every step with WGPU_ADAPTER_NAME, WGPU_BACKEND,
# D2VLA_TEST_BACKENDS and D2VLA_BENCH_BACKENDS: a step that cannot open it fails, none falls back to a
# software adapter. Variables already set (D2VLA_GEMM_SHAPES, D2VLA_GEMM_VARIANTS, D2VLA_BENCH_QUICK,
# D2VLA_BENCH_MODEL, D2VLA_EMBED_VOCAB) are kept; CRITERION_ARGS (default "--warm-up-time 0.5
# --measurement-time 2"), MID_ARGS (default "--preset mid"), OPENPI_TINY_ARGS (default "--warmup 3
# --calls 10") and OPENPI_TINY_WEIGHTS (default "f32 bf16") shorten a dry run. Exit status: 0 when every step
# passed, 1 when one failed or ran out of budget, 2 for bad arguments, 3 without a hardware adapter.
set -uo pipefail

START=$(date +%s)
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SHARED="${D2VLA_SHARED:-$(dirname "$REPO")/shared}"
DEFAULT_BENCHES="gemm,attention,mha,norm,softmax,elementwise,patch,kv_residual,score,select,embed,time,resize,model,episode"
BACKEND=""
ADAPTER="${WGPU_ADAPTER_NAME:-}"
RES="${OUT:-}"
BUDGET=570
TESTS=all
BENCHES=default
ALLOW_SOFTWARE=0
DRY=0

usage() {
  sed -n '2,17p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
  exit "${1:-0}"
}
bad() { echo "gpu-check: $*" >&2; exit 2; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    --backend) BACKEND="${2:-}"; [[ -n "$BACKEND" ]] || bad "--backend needs a name"; shift 2 ;;
    --adapter) ADAPTER="${2:-}"; [[ -n "$ADAPTER" ]] || bad "--adapter needs a name"; shift 2 ;;
    --out) RES="${2:-}"; [[ -n "$RES" ]] || bad "--out needs a folder"; shift 2 ;;
    --budget) BUDGET="${2:-}"; [[ "$BUDGET" =~ ^[0-9]+$ ]] || bad "--budget needs seconds"; shift 2 ;;
    --tests) TESTS="${2:-}"; [[ -n "$TESTS" ]] || bad "--tests needs a list"; shift 2 ;;
    --benches) BENCHES="${2:-}"; [[ -n "$BENCHES" ]] || bad "--benches needs a list"; shift 2 ;;
    --allow-software) ALLOW_SOFTWARE=1; shift ;;
    --plan) DRY=1; shift ;;
    -h|--help) usage 0 ;;
    *) echo "gpu-check: unknown argument '$1'" >&2; usage 2 ;;
  esac
done
case "$BACKEND" in
  ""|vulkan|metal|dx12|gl) ;;
  *) bad "--backend '$BACKEND': vulkan, metal, dx12 or gl" ;;
esac
[[ "$BENCHES" == default ]] && BENCHES="$DEFAULT_BENCHES"
[[ "$BENCHES" == none ]] && BENCHES=""
IFS=',' read -r -a BENCH_LIST <<<"$BENCHES"
for b in "${BENCH_LIST[@]}"; do
  [[ -f "$REPO/benches/$b.rs" ]] || bad "--benches: no benches/$b.rs"
done
TEST_LIST=()
if [[ "$TESTS" != all && "$TESTS" != none ]]; then
  IFS=',' read -r -a TEST_LIST <<<"$TESTS"
  for t in "${TEST_LIST[@]}"; do
    [[ -f "$REPO/tests/$t.rs" ]] || bad "--tests: no tests/$t.rs"
  done
fi

[[ -n "$RES" ]] || RES="${TMPDIR:-/tmp}/d2vla-gpu-check-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$RES" || bad "cannot create $RES"
RES="$(cd "$RES" && pwd)"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/d2vla-xdg}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
cd "$REPO" || exit 1
D2VLA="$REPO/target/release/d2vla"
SUMMARY="$RES/summary.txt"
: >"$SUMMARY"
FAILED=0

say() { echo "== $*"; }
elapsed() { echo $(( $(date +%s) - START )); }
note() { echo "$*" | tee -a "$SUMMARY"; }

# step NAME LOG CAP CMD...: runs CMD with its output in LOG, under min(CAP, what is left of the budget)
# seconds; records status and time in the summary.
step() {
  local name="$1" log="$2" cap="$3"
  shift 3
  local left=$(( BUDGET - $(elapsed) ))
  local limit=$(( cap < left ? cap : left ))
  if (( limit < 5 )); then
    printf '%-28s %-12s %6s  %s\n' "$name" "SKIPPED" "-" "out of budget" | tee -a "$SUMMARY"
    FAILED=1
    return 1
  fi
  say "$name (up to ${limit}s) > $log"
  local t0 rc
  t0=$(date +%s)
  { echo "\$ $*"; echo; } >"$RES/$log"
  timeout --kill-after=10 "$limit" "$@" >>"$RES/$log" 2>&1
  rc=$?
  local dt=$(( $(date +%s) - t0 )) status=ok
  if (( rc == 124 || rc == 137 )); then status="TIMEOUT"; FAILED=1
  elif (( rc != 0 )); then status="FAILED rc=$rc"; FAILED=1
  fi
  printf '%-28s %-12s %5ss  %s\n' "$name" "$status" "$dt" "$log" | tee -a "$SUMMARY"
  return $rc
}

finish() {
  note ""
  note "total $(elapsed)s of a ${BUDGET}s budget; results in $RES"
  if (( FAILED )); then note "gpu-check: SOME STEPS FAILED (see the logs above)"; exit 1; fi
  note "gpu-check: all steps passed"
  exit 0
}

# ---- the plan ----
if [[ "$TESTS" == all ]]; then
  TEST_ARGS=(--workspace --lib --bins --tests)
elif [[ "$TESTS" == none ]]; then
  TEST_ARGS=()
else
  TEST_ARGS=()
  for t in "${TEST_LIST[@]}"; do TEST_ARGS+=(--test "$t"); done
fi
BENCH_ARGS=()
for b in "${BENCH_LIST[@]}" openpi_tiny; do BENCH_ARGS+=(--bench "$b"); done
# Criterion's sampling, shortened: 10 samples per case, 0.5 s warm-up, 2 s measurement.
read -r -a CRIT <<<"${CRITERION_ARGS:---warm-up-time 0.5 --measurement-time 2}"
read -r -a MID_ARGS <<<"${MID_ARGS:---preset mid}"
read -r -a TINY_ARGS <<<"${OPENPI_TINY_ARGS:---warmup 3 --calls 10}"
read -r -a TINY_WEIGHTS <<<"${OPENPI_TINY_WEIGHTS:-f32 bf16}"

{
  echo "gpu-check $(date -u +%FT%TZ) on $(uname -n), $(nproc) cores"
  echo "repository $REPO at $(git rev-parse --short HEAD 2>/dev/null || echo '?')$(git diff --quiet HEAD 2>/dev/null || echo ' (with local changes)')"
  echo "tests: $TESTS; kernel benches: ${BENCHES:-none}; budget ${BUDGET}s"
} | tee -a "$SUMMARY"
if (( DRY )); then
  echo
  echo "plan:"
  echo "  cargo test --release --no-run ${TEST_ARGS[*]}; cargo bench --no-run ${BENCH_ARGS[*]}"
  echo "  $D2VLA info ${BACKEND:+--backend $BACKEND}   (fails unless the chosen adapter is hardware$( ((ALLOW_SOFTWARE)) && echo ', overridden by --allow-software'))"
  [[ ${#TEST_ARGS[@]} -gt 0 ]] && echo "  cargo test --release ${TEST_ARGS[*]}"
  for b in "${BENCH_LIST[@]}"; do
    case "$b" in
      attention) echo "  D2VLA_BENCH_QUICK=${D2VLA_BENCH_QUICK:-10} cargo bench --bench $b" ;;
      model|episode) echo "  D2VLA_BENCH_MODEL=${D2VLA_BENCH_MODEL:-mid} cargo bench --bench $b -- ${CRIT[*]}" ;;
      *) echo "  cargo bench --bench $b -- ${CRIT[*]}" ;;
    esac
  done
  echo "  $D2VLA bench ${MID_ARGS[*]} --backend <the adapter's backend>"
  for w in "${TINY_WEIGHTS[@]}"; do
    echo "  cargo bench --bench openpi_tiny -- --config <openpi-tiny.config.json> --weights $w ${TINY_ARGS[*]}"
  done
  echo "  results: $RES"
  exit 0
fi

# ---- the adapters, and the hardware check ----
[[ -n "$ADAPTER" ]] && export WGPU_ADAPTER_NAME="$ADAPTER"
chosen() { sed -n '/^chosen:/,$p' "$RES/info.txt" | sed -n "s/^  $1: //p" | head -1; }
# check_adapter PREFIX: `d2vla info` (on --backend's backend), the chosen adapter into NAME, KIND, BK;
# exit 3 when it is a software adapter (unless --allow-software)
check_adapter() {
  local pre="$1"
  step "${pre}adapters (d2vla info)" adapters.txt 60 "$D2VLA" info || { note "gpu-check: d2vla info failed"; finish; }
  if [[ -n "$BACKEND" ]]; then
    step "${pre}adapter on $BACKEND" info.txt 60 "$D2VLA" info --backend "$BACKEND" \
      || { note "gpu-check: no adapter on backend $BACKEND (see $RES/info.txt)"; finish; }
  else
    cp "$RES/adapters.txt" "$RES/info.txt"
  fi
  NAME="$(chosen adapter)"
  KIND="$(chosen 'device type')"
  BK="$(chosen backend | tr '[:upper:]' '[:lower:]')"
  if [[ -z "$NAME" || -z "$BK" ]]; then
    note "gpu-check: could not read the chosen adapter from $RES/info.txt"; FAILED=1; finish
  fi
  if [[ "$KIND" == Cpu* && $ALLOW_SOFTWARE == 0 ]]; then
    {
      echo "adapters found:"
      sed -n 's/^  - /  - /p' "$RES/adapters.txt"
      echo
      echo "gpu-check: ERROR: NO HARDWARE GPU ADAPTER. wgpu picked '$NAME' ($BK), a software (CPU) adapter."
      echo "  Every adapter found is listed above. Install the GPU's Vulkan driver (NVIDIA: the driver's"
      echo "  Vulkan ICD, e.g. libnvidia-gl-*; AMD/Intel: mesa-vulkan-drivers), or name the adapter with"
      echo "  --adapter / --backend. --allow-software runs this script on the software adapter anyway."
    } | tee -a "$SUMMARY" >&2
    exit 3
  fi
}
# A binary from an earlier build answers before the build is spent; the built one decides.
[[ -x "$D2VLA" ]] && check_adapter "pre-build: "

# ---- build: one release build shared by the tests, the benches and the binary ----
# (no separate `cargo build --release`: without the dev-dependencies' features it would build wgpu a
# second time; cargo builds the binary for the integration tests and benches anyway)
BUILD="true"
[[ ${#TEST_ARGS[@]} -gt 0 ]] && BUILD="cargo test --release --no-run $(printf '%q ' "${TEST_ARGS[@]}")"
BUILD="$BUILD && cargo bench --no-run $(printf '%q ' "${BENCH_ARGS[@]}") && test -x $(printf '%q' "$D2VLA")"
step "build" build.log 400 bash -c "$BUILD" || { note "gpu-check: the build failed; see $RES/build.log"; FAILED=1; finish; }

check_adapter ""
echo "adapters found:" | tee -a "$SUMMARY"
sed -n 's/^  - /  - /p' "$RES/adapters.txt" | tee -a "$SUMMARY"
note "chosen: $NAME ($BK, $KIND)"
[[ "$KIND" == Cpu* ]] && note "WARNING: $NAME is a SOFTWARE adapter; --allow-software runs the checks on it anyway: these are not GPU figures"
# Pin the adapter for every step below: the tests and benches open it by name or fail.
export WGPU_ADAPTER_NAME="$NAME" WGPU_BACKEND="$BK" D2VLA_TEST_BACKENDS="$BK" D2VLA_BENCH_BACKENDS="$BK"
note "pinned: WGPU_ADAPTER_NAME='$NAME' WGPU_BACKEND=$BK D2VLA_TEST_BACKENDS=$BK D2VLA_BENCH_BACKENDS=$BK"
note ""

# ---- tests ----
if [[ ${#TEST_ARGS[@]} -gt 0 ]]; then
  step "tests" tests.log 300 cargo test --release "${TEST_ARGS[@]}"
  awk '/^test result:/ { p += $4; f += $6; i += $8 } END { printf "  tests: %d passed, %d failed, %d ignored\n", p, f, i }' \
    "$RES/tests.log" | tee -a "$SUMMARY"
  grep -E '^test .* FAILED$' "$RES/tests.log" | head -20 | sed 's/^/  /' | tee -a "$SUMMARY"
fi

# ---- kernel benches at the pi05 shapes ----
export D2VLA_GEMM_VARIANTS="${D2VLA_GEMM_VARIANTS:-sg,rb,tiled}"
QUICK="${D2VLA_BENCH_QUICK:-10}"
for b in "${BENCH_LIST[@]}"; do
  case "$b" in
    # criterion would sample a prefill-size attention for minutes on a slow adapter: n timed calls instead
    # (its bench reads every non-flag argument as a filter, so no criterion arguments)
    attention) step "bench $b" "bench-$b.log" 120 env D2VLA_BENCH_QUICK="$QUICK" \
                 cargo bench -q --bench "$b" ;;
    model|episode) step "bench $b (${D2VLA_BENCH_MODEL:-mid})" "bench-$b.log" 120 \
                 env D2VLA_BENCH_MODEL="${D2VLA_BENCH_MODEL:-mid}" cargo bench -q --bench "$b" -- "${CRIT[@]}" ;;
    *) step "bench $b" "bench-$b.log" 90 cargo bench -q --bench "$b" -- "${CRIT[@]}" ;;
  esac
done
# every bench prints its figures as "<id>: <time> ms/iter, <GFLOP/s>, <GB/s> ..."; attention's quick mode its own lines
if [[ ${#BENCH_LIST[@]} -gt 0 ]]; then
  for b in "${BENCH_LIST[@]}"; do
    [[ -f "$RES/bench-$b.log" ]] && grep -E 'ms/iter|GFLOP/s|GB/s' "$RES/bench-$b.log" | grep -v '^Benchmarking'
  done >"$RES/kernels.txt"
  note "  kernel figures: $(wc -l <"$RES/kernels.txt") lines in kernels.txt"
fi

# ---- d2vla bench at mid ----
step "d2vla bench ${MID_ARGS[*]}" bench-mid.txt 150 "$D2VLA" bench "${MID_ARGS[@]}" --backend "$BK"

# ---- the openpi config ----
CONFIG="$SHARED/bench/openpi-tiny.config.json"
if [[ ! -f "$CONFIG" ]]; then
  # A copy of shared/bench/openpi-tiny.config.json (openpi's tiny π0.5 config as a d2vla record), for a
  # machine without the shared folder.
  CONFIG="$RES/openpi-tiny.config.json"
  cat >"$CONFIG" <<'JSON'
{
  "vision": { "image_size": 224, "patch_size": 14, "width": 32, "depth": 2, "heads": 2, "mlp": 128 },
  "vlm": { "width": 64, "depth": 4, "heads": 8, "kv_heads": 1, "head_dim": 16, "mlp": 128, "vocab": 2048,
           "rope_theta": 10000.0 },
  "expert": { "width": 64, "depth": 4, "heads": 8, "kv_heads": 1, "head_dim": 16, "mlp": 128 },
  "adapter": null,
  "cameras": 3,
  "instruction_slots": 16,
  "action_dim": 32,
  "action_horizon": 10,
  "state_token": false,
  "norm_eps": 1e-06
}
JSON
fi
for w in "${TINY_WEIGHTS[@]}"; do
  step "openpi config ($w weights)" "openpi-tiny-$w.log" 90 cargo bench -q --bench openpi_tiny -- \
    --config "$CONFIG" --weights "$w" "${TINY_ARGS[@]}" --json-out "$RES/openpi_tiny.jsonl"
  grep -E '^openpi_tiny/' "$RES/openpi-tiny-$w.log" | sed 's/^/  /' | tee -a "$SUMMARY"
done

finish
