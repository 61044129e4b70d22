#!/usr/bin/env bash
# Issue 13, goal 1's yardstick: openpi's own JAX π0.5 and d2vla on openpi's tiny config, back to
# back in one run, and the ratios d2vla / openpi per call and per part. Not part of CI.
#
#   benches/openpi-compare.sh [--openpi-mirror DIR] [--calls M] [--warmup N] [--openpi-calls K]
#                             [--no-repeat] [--backend vulkan|gl] [--out DIR]
#
# Order: build everything first (no compiler competes with the timings), then openpi, d2vla, and
# openpi again (unless --no-repeat) so the machine's drift shows beside the ratios.
#
#   openpi: shared/bench/openpi/bench.py --config tiny --dtype float32 (its `Pi0(pi05=True)`
#           sample_actions, 10 Euler steps, jitted, XLA:CPU defaults): median per call, and the split
#           SigLIP×3 + text embedding / VLM prefill / 10 Euler steps.
#   d2vla:  `cargo bench --bench openpi_tiny` on a checkpoint `d2vla init --config
#           shared/bench/openpi-tiny.config.json` writes: single-frame mode, N warm-up then M measured
#           calls, median per call (Episode::step) and per stage (Episode::step_profiled).
#
# Environment (all optional):
#   D2VLA_SHARED   the shared folder with bench/          default: ../shared beside the repository
#   VENV           openpi's venv                           default /tmp/openpi-venv
#   OPENPI_EXPORT  openpi's exported tree                  default /tmp/openpi-src
#   OPENPI_MIRROR  a git checkout or mirror of openpi holding OPENPI_REV, for setup.sh (or --openpi-mirror);
#                  needed only while the venv or the exported tree is missing: no default
#   OPENPI_REV     revision setup.sh exports               default 15a9616a00943ada6c20a0f158e3adb39df2ccac
#   D2VLA_BENCH_BACKENDS  d2vla's backend (--backend wins) default vulkan (lavapipe on a machine without a GPU)
#   WGPU_ADAPTER_NAME     which adapter of that backend
#   OUT            results folder when --out is not given  default a new folder under /tmp
#
# Setup, once: openpi is public (https://github.com/Physical-Intelligence/openpi):
#   git clone --mirror https://github.com/Physical-Intelligence/openpi.git DIR
#   benches/openpi-compare.sh --openpi-mirror DIR
# When the venv or the exported tree is missing this script runs setup.sh with the mirror and
# OPENPI_REV (it exports that revision to OPENPI_EXPORT and builds the venv at VENV); later runs
# reuse them and need no mirror.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
SHARED="${D2VLA_SHARED:-$(dirname "$REPO")/shared}"
VENV="${VENV:-/tmp/openpi-venv}"
OPENPI_EXPORT="${OPENPI_EXPORT:-/tmp/openpi-src}"
OPENPI_MIRROR="${OPENPI_MIRROR:-}"
OPENPI_REV="${OPENPI_REV:-15a9616a00943ada6c20a0f158e3adb39df2ccac}"
CALLS=8
WARMUP=3
OPENPI_CALLS=10
REPEAT=1
BACKEND="${D2VLA_BENCH_BACKENDS:-vulkan}"
RES="${OUT:-}"

usage() {
  sed -n '2,/^set -euo/p' "${BASH_SOURCE[0]}" | sed '$d' | sed 's/^# \{0,1\}//'
  exit "${1:-0}"
}
while [[ $# -gt 0 ]]; do
  case "$1" in
    --calls) CALLS="${2:?--calls needs a count}"; shift 2 ;;
    --warmup) WARMUP="${2:?--warmup needs a count}"; shift 2 ;;
    --openpi-calls) OPENPI_CALLS="${2:?--openpi-calls needs a count}"; shift 2 ;;
    --no-repeat) REPEAT=0; shift ;;
    --backend) BACKEND="${2:?--backend needs a name}"; shift 2 ;;
    --out) RES="${2:?--out needs a folder}"; shift 2 ;;
    --openpi-mirror) OPENPI_MIRROR="${2:?--openpi-mirror needs a folder}"; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "openpi-compare: unknown argument '$1'" >&2; usage 2 ;;
  esac
done
for n in "$CALLS" "$WARMUP" "$OPENPI_CALLS"; do
  [[ "$n" =~ ^[0-9]+$ ]] || { echo "openpi-compare: '$n' is not a count" >&2; exit 2; }
done
[[ "$CALLS" -ge 1 && "$OPENPI_CALLS" -ge 1 ]] || { echo "openpi-compare: --calls and --openpi-calls must be >= 1" >&2; exit 2; }

CONFIG="$SHARED/bench/openpi-tiny.config.json"
BENCH_PY="$SHARED/bench/openpi/bench.py"
[[ -f "$CONFIG" && -f "$BENCH_PY" ]] || {
  echo "openpi-compare: no $CONFIG or $BENCH_PY; point D2VLA_SHARED at the folder holding bench/" >&2; exit 1; }
[[ -n "$RES" ]] || RES="$(mktemp -d /tmp/openpi-compare.XXXXXX)"
mkdir -p "$RES"
RES="$(cd "$RES" && pwd)"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/d2vla-xdg}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
say() { echo "== $*" >&2; }
say "results in $RES"

# ---- openpi's venv (setup.sh when it is missing) ----
if [[ ! -x "$VENV/bin/python" || ! -d "$OPENPI_EXPORT/src/openpi" ]]; then
  if ! git -C "$OPENPI_MIRROR" rev-parse --verify -q "$OPENPI_REV^{commit}" >/dev/null 2>&1 \
     && [[ ! -d "$OPENPI_EXPORT/src/openpi" ]]; then
    echo "openpi-compare: no openpi venv at $VENV, and no openpi checkout holding $OPENPI_REV${OPENPI_MIRROR:+ at $OPENPI_MIRROR}." >&2
    echo "  Get one:  git clone --mirror https://github.com/Physical-Intelligence/openpi.git DIR" >&2
    echo "  then:     $0 --openpi-mirror DIR" >&2
    exit 1
  fi
  say "building openpi's venv: setup.sh (log $RES/openpi-setup.log)"
  VENV="$VENV" OPENPI_EXPORT="$OPENPI_EXPORT" OPENPI_MIRROR="$OPENPI_MIRROR" OPENPI_REV="$OPENPI_REV" \
    bash "$SHARED/bench/openpi/setup.sh" >"$RES/openpi-setup.log" 2>&1 \
    || { tail -20 "$RES/openpi-setup.log" >&2; echo "openpi-compare: setup.sh failed" >&2; exit 1; }
fi

# ---- build d2vla first: nothing compiles while either side is timed ----
say "building d2vla (release) and the openpi_tiny bench"
(cd "$REPO" && cargo build --release --bin d2vla -q && cargo bench --bench openpi_tiny --no-run -q) \
  >"$RES/build.log" 2>&1 || { tail -30 "$RES/build.log" >&2; echo "openpi-compare: build failed" >&2; exit 1; }
CKPT="$RES/openpi-tiny.safetensors"
"$REPO/target/release/d2vla" init --config "$CONFIG" --out "$CKPT" >"$RES/init.log"

load() { echo "$1 $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null)" >>"$RES/loadavg.txt"; }
run_openpi() {  # $1: tag
  load "openpi-$1"
  say "openpi JAX ($1), log $RES/openpi-$1.log"
  OPENPI_SRC="$OPENPI_EXPORT/src" "$VENV/bin/python" "$BENCH_PY" --config tiny --dtype float32 \
    --calls "$OPENPI_CALLS" --out "$RES/openpi.jsonl" --tag "$1" >"$RES/openpi-$1.log" 2>&1 \
    || { tail -20 "$RES/openpi-$1.log" >&2; echo "openpi-compare: openpi's bench.py failed" >&2; exit 1; }
}
spin_check() {  # the bench's 2-core spin check (~1 s when both cores are free), one JSON line
  (cd "$SHARED/bench/openpi" && "$VENV/bin/python" -c \
    'import json, spin; r = spin.check(spin.calibrate()); r["at"] = "'"$1"'"; print(json.dumps(r))') \
    >>"$RES/d2vla-spin.jsonl" 2>/dev/null || true
}

run_openpi run1
say "d2vla on $BACKEND (${WGPU_ADAPTER_NAME:-default adapter}), log $RES/d2vla.log"
load d2vla
spin_check "d2vla before"
(cd "$REPO" && D2VLA_BENCH_BACKENDS="$BACKEND" cargo bench -q --bench openpi_tiny -- \
  --checkpoint "$CKPT" --warmup "$WARMUP" --calls "$CALLS" --json-out "$RES/d2vla.jsonl") \
  >"$RES/d2vla.log" 2>&1 || { tail -30 "$RES/d2vla.log" >&2; echo "openpi-compare: the d2vla bench failed" >&2; exit 1; }
spin_check "d2vla after"
grep -v '^openpi_tiny_json' "$RES/d2vla.log" | grep '^openpi_tiny' >&2 || true
[[ $REPEAT == 1 ]] && run_openpi run2
load end

# ---- the table ----
python3 - "$RES" <<'PY' | tee "$RES/summary.txt"
import json, os, statistics, sys
res = sys.argv[1]
op = [json.loads(l) for l in open(os.path.join(res, "openpi.jsonl")) if l.strip()]
d2 = [json.loads(l) for l in open(os.path.join(res, "d2vla.jsonl")) if l.strip()]
spins = []
if os.path.exists(os.path.join(res, "d2vla-spin.jsonl")):
    spins = [json.loads(l) for l in open(os.path.join(res, "d2vla-spin.jsonl")) if l.strip()]

def op_median(r, part):
    """bench.py's median over the calls its spin checks kept; over all calls when none was kept."""
    s = r["sample_actions"] if part == "whole" else r["parts"][part]
    if s.get("median_s") is not None:
        return s["median_s"], True
    return statistics.median(c["wall_s"] for c in s["calls"]), False

parts = [("whole call", "whole", "whole_s", 1.5),
         ("SigLIP (+ text embed)", "embed_prefix", "siglip_s", None),
         ("VLM prefill", "prefill", "prefill_s", 1.5),
         ("10-step solve", "denoise10", "solve_s", 2.0)]
d = d2[-1]
tags = [r.get("tag") or f"run{i + 1}" for i, r in enumerate(op)]
print()
print(f"openpi's tiny pi0.5 config, f32, single-frame, batch 1 -- one run, {os.uname().nodename}")
print(f"  openpi: JAX {op[0]['jax']} on {', '.join(op[0]['devices'])}, XLA_FLAGS {op[0]['xla_flags']}")
print(f"  d2vla:  {d['adapter']}, {d['calls']} calls after {d['warmup']} warm-up, stages on the {d['stage_clock']} clock,"
      f" {d['dispatches_per_call']} dispatches per call")
busy = []
for r, t in zip(op, tags):
    bad = sum(not s["ok"] for s in r["spins"])
    if bad:
        busy.append(f"openpi {t}: {bad}/{len(r['spins'])} spin checks failed")
bad = [s for s in spins if not s["ok"]]
if bad:
    busy.append(f"d2vla: {len(bad)}/{len(spins)} spin checks failed")
if os.path.exists(os.path.join(res, "loadavg.txt")):
    print("  load average (1/5/15 min) before each part: " + "; ".join(
        l.strip() for l in open(os.path.join(res, "loadavg.txt")) if l.strip()))
if busy:
    print("  WARNING: the two cores were not both free (" + "; ".join(busy) + "):"
          " medians are over all calls, and the ratios carry that noise")
print()
head = f"{'part':<24}" + "".join(f"{'openpi ' + t:>14}" for t in tags) + f"{'d2vla':>12}{'d2vla/openpi':>14}{'target':>9}  verdict"
print(head)
print("-" * len(head))
out = {"openpi": {}, "d2vla": {}, "ratio": {}, "target": {}}
for label, opk, dk, target in parts:
    ms = [op_median(r, opk)[0] for r in op]
    o = statistics.mean(ms)
    v = d.get(dk)
    ratio = v / o if v else None
    verdict = "" if target is None or ratio is None else ("ok" if ratio <= target else "over")
    out["openpi"][opk] = ms
    out["d2vla"][dk] = v
    out["ratio"][label] = ratio
    out["target"][label] = target
    row = f"{label:<24}" + "".join(f"{m * 1e3:>11.1f} ms" for m in ms)
    row += f"{v * 1e3:>9.1f} ms" if v else f"{'-':>12}"
    row += f"{ratio:>13.2f}x" if ratio else f"{'-':>14}"
    row += f"{('<= %.1fx' % target) if target else '':>9}  {verdict}"
    print(row)
print()
print(f"  ratio = d2vla median / mean of the openpi runs' medians; openpi's SigLIP row is embed_prefix"
      f" (SigLIP x3 + text embedding), d2vla's the 'siglip' stage")
gf = op[0]["flops"]
print(f"  analytical GFLOP per call: openpi {gf['total'] / 1e9:.3f} (prefill {gf['prefill'] / 1e9:.3f}, solve {gf['denoise'] / 1e9:.3f});"
      f" d2vla {d['gflop']['total']:.3f} (prefill {d['gflop']['prefill']:.3f}, solve {d['gflop']['solve']:.3f});"
      f" d2vla's whole call {d['gflops']['whole']:.2f} GFLOP/s")
others = {k: v for k, v in d["stages_s"].items() if k not in ("siglip", "vlm prefill", "expert solve")}
if others:
    print("  d2vla's other stages: " + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in others.items()))
print("SUMMARY_JSON " + json.dumps(out))
PY
say "done: $RES/summary.txt"
