#!/usr/bin/env bash
# The CUDA run of issue 16, at most ~8 minutes on a CUDA machine; every result goes to OUT as JSON.
#   tools/gpu_check.sh OUT                      # DEVICE=cuda (default)
#   DEVICE=cpu QUICK=1 tools/gpu_check.sh OUT   # dry run of the same steps on the CPU, small sizes
# Steps (each under its own time limit; a failed step is recorded and the next one runs):
#   1. the golden end-to-end checks of the network on DEVICE (test/test_golden_end_to_end.py, RDMNET_TEST_DEVICE);
#   2. rdmnet benchmark --device DEVICE: per-stage latency of one real KITTI pair, official and small configs
#      (random weights) and the shipped model;
#   3. a 10 Hz replay with the network on every scan (odometry.network_every_scan: true) of a simulated HDL-64E
#      drive, through rdmnet compare (scans/s, CPU ms/scan, drift, peak memory);
#   4. OUT/gpu_check.json: provenance, each step's exit status and wall time, the headline figures.
# Env: PYTHON (default python3), RDMNET_SHARED (default ../shared beside the checkout: data/ and golden/),
#      SCANS (replay length, default 150; QUICK 8), RUNS (benchmark runs, default 5; QUICK 1),
#      LIMIT_SCALE (multiplies the step limits; default 1 on CUDA, 3 on the CPU).
set -uo pipefail
OUT=${1:?usage: tools/gpu_check.sh OUT_DIR}
DEVICE=${DEVICE:-cuda}
QUICK=${QUICK:-0}
PY=${PYTHON:-python3}
REPO=$(cd "$(dirname "$0")/.." && pwd)
export RDMNET_SHARED=${RDMNET_SHARED:-$REPO/../shared}
if [ "$QUICK" = 1 ]; then SCANS=${SCANS:-8}; RUNS=${RUNS:-1}; else SCANS=${SCANS:-150}; RUNS=${RUNS:-5}; fi
# Step limits add up to 450 s on CUDA (the 8-minute budget, with room for start-up); the CPU dry run gets 3x.
if [ "$DEVICE" = cpu ]; then SCALE=${LIMIT_SCALE:-3}; else SCALE=${LIMIT_SCALE:-1}; fi
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
cd "$REPO"
STEPS="$OUT/steps.tsv"
: > "$STEPS"
step() {  # name, time limit in s, command...
  local name=$1 limit=$(($2 * SCALE)); shift 2
  local t0=$SECONDS
  echo "== $name (limit ${limit}s)"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  local rc=$?
  printf '%s\t%s\t%s\n' "$name" "$rc" "$((SECONDS - t0))" >> "$STEPS"
  echo "   exit $rc after $((SECONDS - t0)) s (log: $OUT/$name.log)"
  tail -3 "$OUT/$name.log"
}
command -v nvidia-smi > /dev/null && nvidia-smi > "$OUT/nvidia_smi.txt" 2>&1

step golden 150 env RDMNET_TEST_DEVICE="$DEVICE" "$PY" -m pytest -q -ra test/test_golden_end_to_end.py \
  --junitxml "$OUT/golden_junit.xml"

CONFIGS=(--config rdmnet_kitti.yaml --config rdmnet_small.yaml --checkpoint rdmnet_core/weights/rdmnet_default.pth)
[ "$QUICK" = 1 ] && CONFIGS=(--config rdmnet_small.yaml)
step benchmark 120 "$PY" -m rdmnet_core.cli benchmark --device "$DEVICE" "${CONFIGS[@]}" --runs "$RUNS" \
  --json "$OUT/benchmark.json"

SIM="$OUT/work/sim10hz"
printf 'odometry:\n  network_every_scan: true\n' > "$OUT/network_every_scan.yaml"
step simulate 60 "$PY" -m rdmnet_core.cli simulate --output "$SIM" --trajectory kitti-06 --seed 6606 \
  --scans "$SCANS" --motion-distortion --no-bag --overwrite --no-progress
step replay_every_scan 120 "$PY" -m rdmnet_core.cli compare --no-sim --no-real --sequence "k06_10hz=$SIM" \
  --methods rdmnet --config "$OUT/network_every_scan.yaml" --device "$DEVICE" --work-dir "$OUT/work/compare" \
  --json "$OUT/replay_every_scan.json"

"$PY" - "$OUT" "$DEVICE" <<'PYEOF'
import json, sys
from pathlib import Path
from rdmnet_core.provenance import provenance
out, device = Path(sys.argv[1]), sys.argv[2]
steps = {}
for line in (out / "steps.tsv").read_text().splitlines():
    name, rc, wall = line.split("\t")
    steps[name] = {"exit": int(rc), "wall_s": int(wall)}
summary = {"provenance": provenance(device=device), "steps": steps}
b = out / "benchmark.json"
if b.is_file():
    lat = json.loads(b.read_text())["latency"]
    summary["pair_latency_ms"] = {k: {s: 1e3 * v for s, v in i["timings_median_s"].items()} for k, i in lat.items()}
    summary["pair_device"] = {k: i.get("device") for k, i in lat.items()}
r = out / "replay_every_scan.json"
if r.is_file():
    row = json.loads(r.read_text())["rows"][0]
    summary["replay_every_scan"] = {k: row.get(k) for k in ("device", "scans_in", "estimates", "scans_per_s",
                                                           "ms_per_scan", "cpu_ms_per_scan", "peak_rss_mb", "error")}
    drift = (row.get("metrics") or {}).get("kitti_drift") or {}
    summary["replay_every_scan"]["drift_percent"] = drift.get("trans_percent")
(out / "gpu_check.json").write_text(json.dumps(summary, indent=1))
print(json.dumps(summary, indent=1))
bad = [n for n, s in steps.items() if s["exit"] != 0]
print("FAILED steps: " + ", ".join(bad) if bad else "all steps passed")
sys.exit(1 if bad else 0)
PYEOF
