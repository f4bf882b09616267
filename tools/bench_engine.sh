#!/usr/bin/env bash
# Engine v2 benchmark of issue 11: the default (GICP tracking + network edges/recovery), the engine with GICP only
# and KISS-ICP on the same simulated sequences (10 Hz, 1.25 Hz, 2.5 Hz highway; HDL-64E, VLP-16, OS1-64), the real
# KITTI seq 00 scans at ~1.8 m and ~9 m spacing, and the gap suite. Writes JSON under OUT.
#   tools/bench_engine.sh OUT [SHARED]
set -euo pipefail
OUT=${1:?usage: bench_engine.sh OUT [SHARED]}
SHARED=${2:-$(cd "$(dirname "$0")/.." && pwd)/../shared}
export RDMNET_SHARED="$SHARED"  # the commands locate the shared data only through it (or --shared)
HERE=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$OUT/seq"
sim() {  # name, simulate args...
  local name=$1; shift
  [ -f "$OUT/seq/$name/poses.txt" ] || { rm -rf "$OUT/seq/$name.tmp"; rdmnet simulate --output "$OUT/seq/$name.tmp" \
    --motion-distortion --no-bag --no-progress "$@" && mv "$OUT/seq/$name.tmp" "$OUT/seq/$name"; }
}
sim k06_10hz --trajectory kitti-06 --seed 6606 --scans 250
sim k06_1.25hz --trajectory kitti-06 --seed 6606 --stride 8 --scans 35
sim k01_2.5hz --trajectory kitti-01 --seed 6101 --stride 4 --scans 60
sim k06_10hz_vlp16 --trajectory kitti-06 --seed 6606 --scans 250 --sensor vlp16
sim k06_1.25hz_os1 --trajectory kitti-06 --seed 6606 --stride 8 --scans 35 --sensor os1-64
REAL=$SHARED/data/kitti00_keyframes_000-099
[ -d "$OUT/seq/real00" ] || python3 "$REAL/expand.py" "$OUT/seq/real00"
[ -d "$OUT/seq/real00_every5" ] || python3 "$REAL/expand.py" "$OUT/seq/real00_every5" --every 5
args=()
for s in k06_10hz k06_1.25hz k01_2.5hz k06_10hz_vlp16 k06_1.25hz_os1 real00 real00_every5; do
  args+=(--sequence "$s=$OUT/seq/$s")
done
rdmnet compare --no-sim --no-real "${args[@]}" --work-dir "$OUT/compare_work" --threads 1 \
  --json "$OUT/compare.json" --markdown "$OUT/compare.md"
python3 "$HERE/bench_gaps.py" "$OUT/seq/k06_10hz" --json "$OUT/gaps.json"
