#!/usr/bin/env bash
# Regenerate the shipped default model (rdmnet_core/weights/rdmnet_default.pth) from nothing:
#   1. simulate the training and validation sequences (fixed paths, sensors and seeds);
#   2. expand the real KITTI seq 00 scans of ../shared/data (scans 0-69 train, 70-99 validate only);
#   3. fine-tune rdmnet_small from the previous default in two stages, each resumable: stage 1
#      (config/train_default.yaml, 2000 steps: both directions, 6 / 10 / 12 m pairs), stage 2
#      (config/train_default_stage2.yaml, 1000 steps: a quarter of the learning rate, the real scans twice as often,
#      their ground truth refined by ICP);
#   4. export the deployable file with its provenance (training config, commits, data recipe, wall time, validations)
#      and the LGR settings of config/rdmnet_small.yaml;
#   5. calibrate the network's confidence on held-out pairs (rdmnet calibrate) into the final file.
#
#   tools/make_default_model.sh WORK_DIR [TIME_BUDGET_S]      # rerun the same line to resume where it stopped
#
# Environment: RDMNET_SHARED (default ../shared), RDMNET_INIT (start weights; default the shipped model),
# THREADS (torch threads, default 1), DEVICE (auto).
set -euo pipefail
WORK=${1:?usage: make_default_model.sh WORK_DIR [TIME_BUDGET_S]}
BUDGET=${2:-7200}
HERE=$(cd "$(dirname "$0")/.." && pwd)
SHARED=${RDMNET_SHARED:-$HERE/../shared}
export RDMNET_SHARED="$SHARED"  # rdmnet simulate finds the KITTI GT paths through it
RDMNET=${RDMNET:-rdmnet}
PYTHON=${PYTHON:-$(dirname "$(command -v "$RDMNET")")/python}  # the interpreter rdmnet runs in (has torch)
THREADS=${THREADS:-1}
DEVICE=${DEVICE:-auto}
INIT=${RDMNET_INIT:-$HERE/rdmnet_core/weights/rdmnet_default.pth}
mkdir -p "$WORK/data"

# name:trajectory:seed:sensor -- training paths 00/02/03/04/05; 07 validates; 01, 06, 08, 09, 10 stay unseen.
SIMS="hdl00:kitti-00:100:hdl64 hdl02:kitti-02:102:hdl64 hdl03:kitti-03:103:hdl64 hdl05:kitti-05:105:hdl64
os102:kitti-02:302:os1-64 vlp03:kitti-03:403:vlp16 os104:kitti-04:504:os1-64 vlp05:kitti-05:605:vlp16
val07:kitti-07:107:hdl64"
for spec in $SIMS; do
  IFS=: read -r name traj seed sensor <<< "$spec"
  out=$WORK/data/$name
  [ -f "$out/poses.txt" ] && continue
  scans=300; [ "$name" = val07 ] && scans=120; [ "$traj" = kitti-04 ] && scans=135   # KITTI 04 is short
  cars=0; [ $((seed % 2)) -eq 0 ] && cars=8     # moving cars (per km) in every other sequence
  rm -rf "$out.tmp"
  "$RDMNET" simulate --output "$out.tmp" --trajectory "$traj" --seed "$seed" --sensor "$sensor" --scans $scans \
    --stride 2 --motion-distortion --moving-cars $cars --no-bag --no-progress
  mv "$out.tmp" "$out"
done

REAL=$SHARED/data/kitti00_keyframes_000-099
if [ ! -f "$WORK/data/real00_train/poses.txt" ]; then
  python3 "$REAL/expand.py" "$WORK/data/real00_train" --first 0 --count 70
  python3 "$REAL/expand.py" "$WORK/data/real00_val" --first 70 --count 30
fi

TRAIN="$WORK/data/hdl00 $WORK/data/hdl02 $WORK/data/hdl03 $WORK/data/hdl05 $WORK/data/os102 $WORK/data/vlp03
$WORK/data/os104 $WORK/data/vlp05"
# The real scans are few (70): listed three times, so about one pair in six is real.
TRAIN="$TRAIN $WORK/data/real00_train $WORK/data/real00_train $WORK/data/real00_train"
VAL="$WORK/data/real00_val $WORK/data/val07"
STAGE1_STEPS=2000
STAGE2_STEPS=1000
# The time budget covers this invocation; a stage that stops on it resumes on the next run of this line.
T0=$SECONDS
left() { echo $((BUDGET - (SECONDS - T0))); }
iteration() {  # iteration of a run's last checkpoint (0 if none)
  [ -f "$1/checkpoints/last.pth" ] || { echo 0; return; }
  "$PYTHON" -c "import sys, torch; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True)['iteration'])" \
    "$1/checkpoints/last.pth"
}
START=(--init-weights "$INIT")
[ -f "$WORK/run/checkpoints/last.pth" ] && START=(--resume)
if [ "$(iteration "$WORK/run")" -lt $STAGE1_STEPS ] && [ "$(left)" -gt 60 ]; then
  "$RDMNET" train --config train_default.yaml --output "$WORK/run" --train $TRAIN --val $VAL --max-steps $STAGE1_STEPS \
    --threads "$THREADS" --workers 1 --device "$DEVICE" --time-budget "$(left)" --no-progress "${START[@]}"
fi
[ "$(iteration "$WORK/run")" -ge $STAGE1_STEPS ] || { echo "stage 1 not finished: run this line again"; exit 0; }
# Stage 2: the real scans six times (about one pair in three), their GT refined by ICP (train.data.icp_refine).
TRAIN2="$TRAIN $WORK/data/real00_train $WORK/data/real00_train $WORK/data/real00_train"
START=(--init-weights "$WORK/run/checkpoints/last.pth")
[ -f "$WORK/run2/checkpoints/last.pth" ] && START=(--resume)
if [ "$(iteration "$WORK/run2")" -lt $STAGE2_STEPS ] && [ "$(left)" -gt 60 ]; then
  "$RDMNET" train --config train_default_stage2.yaml --output "$WORK/run2" --train $TRAIN2 --val $VAL \
    --max-steps $STAGE2_STEPS --threads "$THREADS" --workers 1 --device "$DEVICE" --time-budget "$(left)" \
    --no-progress "${START[@]}"
fi
[ "$(iteration "$WORK/run2")" -ge $STAGE2_STEPS ] || { echo "stage 2 not finished: run this line again"; exit 0; }
# 5. Held-out calibration set with failures among them: a VLP-16 drive on a path and seed never trained on.
cal=$WORK/data/cal_vlp08
if [ ! -f "$cal/poses.txt" ]; then
  rm -rf "$cal.tmp"
  "$RDMNET" simulate --output "$cal.tmp" --trajectory kitti-08 --seed 808 --sensor vlp16 --scans 60 --stride 2 \
    --motion-distortion --no-bag --no-progress
  mv "$cal.tmp" "$cal"
fi
# The data recipe goes into the model file's provenance (rdmnet info prints it).
python3 - "$WORK/recipe.json" "$SIMS" "$STAGE1_STEPS" "$STAGE2_STEPS" <<'PY'
import json, sys
sims = [dict(zip(("name", "trajectory", "seed", "sensor"), s.split(":"))) for s in sys.argv[2].split()]
stage1_steps, stage2_steps = int(sys.argv[3]), int(sys.argv[4])
json.dump({"command": "tools/make_default_model.sh", "simulated": sims,
           "simulate_options": "--scans 300 (val07 120, kitti-04 135) --stride 2 --motion-distortion, "
                               "--moving-cars 8 for even seeds",
           "real_scans": {"source": "shared/data/kitti00_keyframes_000-099 (KITTI seq 00 frames 15-264)",
                          "train": "scans 0-69 (listed 3x in stage 1, 6x in stage 2; stage 2 with ICP-refined ground truth)",
                          "validation_only": "scans 70-99"},
           "stages": [{"config": "train_default.yaml", "init": "the previous shipped model", "steps": stage1_steps},
                      {"config": "train_default_stage2.yaml", "init": "stage 1", "steps": stage2_steps}],
           "calibration_sets": ["real00_val", "val07", "cal_vlp08 (kitti-08, seed 808, vlp16, 60 scans)"]},
          open(sys.argv[1], "w"), indent=1)
PY
# The LGR settings of today's rdmnet_small.yaml (coarse-to-fine hypothesis selection) go into the file.
"$RDMNET" export "$WORK/run2/checkpoints/last.pth" "$WORK/rdmnet_uncalibrated.pth" --recipe "$WORK/recipe.json" \
  --matching-config rdmnet_small.yaml
"$RDMNET" calibrate "$WORK/rdmnet_uncalibrated.pth" --output "$WORK/rdmnet_default.pth" --json "$WORK/calibration.json" \
  --sequence "$WORK/data/real00_val" --sequence "$WORK/data/val07" --sequence "$cal" --stride 2 --no-progress
"$RDMNET" info "$WORK/rdmnet_default.pth"
echo "model: $WORK/rdmnet_default.pth (copy to rdmnet_core/weights/ to ship it)"
