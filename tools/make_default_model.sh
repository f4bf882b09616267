#!/usr/bin/env bash
# Build the candidate next default model from the previous release's weights (not what is shipped today: the shipped
# file keeps the previous release's weights, README "Training"):
#   1. simulate the training and validation sequences (fixed paths, sensors and seeds);
#   2. expand the real KITTI seq 00 scans of ../shared/data (scans 0-69 train, 70-99 validate only);
#   3. fine-tune rdmnet_small from the previous release (trained on simulated HDL-64E only; its file is taken from
#      the git history, commit 40f6f10) with config/train_default_forward.yaml, 1500 steps, resumable: pairs in the
#      training order at 6 / 10 / 12 m, three sensors, the real scans one pair in three with ICP-refined ground truth;
#   4. export the deployable file with its provenance (training config, commits, data recipe, wall time, validations)
#      and the LGR and inference settings of config/rdmnet_small.yaml (coarse-to-fine LGR, plane-to-plane solve,
#      symmetric registration, yaw and forward-shift hypotheses, a refinement pass);
#   5. calibrate the network's confidence on held-out pairs (rdmnet calibrate) into the final file.
#
#   tools/make_default_model.sh WORK_DIR [TIME_BUDGET_S]      # rerun the same line to resume where it stopped
#
# Environment: RDMNET_SHARED (default ../shared), RDMNET_INIT (start weights; default the previous release's file),
# THREADS (torch threads, default 1), DEVICE (auto). The bidirectional two-stage recipe of the round before
# (train_default.yaml, train_default_stage2.yaml) is in the git history of this file (commit 40f6f10).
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
mkdir -p "$WORK/data"
PREVIOUS=40f6f10  # the release before this recipe: the weights of 2625 steps on simulated HDL-64E (rdmnet info)
INIT=${RDMNET_INIT:-$WORK/previous_release.pth}
if [ ! -f "$INIT" ]; then
  git -C "$HERE" show "$PREVIOUS:rdmnet_core/weights/rdmnet_default.pth" > "$INIT.tmp" \
    || { echo "no git history with commit $PREVIOUS here: set RDMNET_INIT to that release's model file"; exit 2; }
  mv "$INIT.tmp" "$INIT"
fi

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
# The real scans are few (70): listed six times, so about one pair in three is real.
for _ in 1 2 3 4 5 6; do TRAIN="$TRAIN $WORK/data/real00_train"; done
VAL="$WORK/data/real00_val $WORK/data/val07"
STEPS=1500
# The time budget covers this invocation; a run that stops on it resumes on the next run of this line.
T0=$SECONDS
left() { echo $((BUDGET - (SECONDS - T0))); }
iteration() {  # iteration of a run's last checkpoint (0 if none)
  [ -f "$1/checkpoints/last.pth" ] || { echo 0; return; }
  "$PYTHON" -c "import sys, torch; print(torch.load(sys.argv[1], map_location='cpu', weights_only=True)['iteration'])" \
    "$1/checkpoints/last.pth"
}
RUN=$WORK/run_forward
START=(--init-weights "$INIT")
[ -f "$RUN/checkpoints/last.pth" ] && START=(--resume)
if [ "$(iteration "$RUN")" -lt $STEPS ] && [ "$(left)" -gt 60 ]; then
  "$RDMNET" train --config train_default_forward.yaml --output "$RUN" --train $TRAIN --val $VAL --max-steps $STEPS \
    --threads "$THREADS" --workers 1 --device "$DEVICE" --time-budget "$(left)" --no-progress "${START[@]}"
fi
[ "$(iteration "$RUN")" -ge $STEPS ] || { echo "training not finished: run this line again"; exit 0; }
# 5. Held-out calibration set with failures among them: a VLP-16 drive on a path and seed never trained on.
cal=$WORK/data/cal_vlp08
if [ ! -f "$cal/poses.txt" ]; then
  rm -rf "$cal.tmp"
  # --max-grade 0: the heights as recorded, as when the shipped file was calibrated (its frames 16-60 are KITTI
  # 08's ramp artefact, see Trajectory.drivable; a wrong-answer-rich stretch, which calibration wants anyway).
  "$RDMNET" simulate --output "$cal.tmp" --trajectory kitti-08 --seed 808 --sensor vlp16 --scans 60 --stride 2 \
    --motion-distortion --no-bag --no-progress --max-grade 0
  mv "$cal.tmp" "$cal"
fi
# The data recipe goes into the model file's provenance (rdmnet info prints it).
python3 - "$WORK/recipe.json" "$SIMS" "$STEPS" "$PREVIOUS" <<'PY'
import json, sys
sims = [dict(zip(("name", "trajectory", "seed", "sensor"), s.split(":"))) for s in sys.argv[2].split()]
steps, previous = int(sys.argv[3]), sys.argv[4]
json.dump({"command": "tools/make_default_model.sh", "simulated": sims,
           "simulate_options": "--scans 300 (val07 120, kitti-04 135) --stride 2 --motion-distortion, "
                               "--moving-cars 8 for even seeds",
           "real_scans": {"source": "shared/data/kitti00_keyframes_000-099 (KITTI seq 00 frames 15-264)",
                          "train": "scans 0-69 (listed 6x: about one pair in three; ground truth refined by ICP)",
                          "validation_only": "scans 70-99"},
           "stages": [{"config": "train_default_forward.yaml",
                       "init": f"the previous release's model file (commit {previous})", "steps": steps}],
           "calibration_sets": ["real00_val", "val07", "cal_vlp08 (kitti-08, seed 808, vlp16, 60 scans)"]},
          open(sys.argv[1], "w"), indent=1)
PY
# The LGR and inference settings of today's rdmnet_small.yaml (coarse-to-fine hypothesis, plane-to-plane solve,
# symmetric registration, yaw and forward-shift hypotheses, a refinement pass).
"$RDMNET" export "$RUN/checkpoints/last.pth" "$WORK/rdmnet_uncalibrated.pth" --recipe "$WORK/recipe.json" \
  --matching-config rdmnet_small.yaml
"$RDMNET" calibrate "$WORK/rdmnet_uncalibrated.pth" --output "$WORK/rdmnet_default.pth" --json "$WORK/calibration.json" \
  --sequence "$WORK/data/real00_val" --sequence "$WORK/data/val07" --sequence "$cal" --stride 2 --no-progress
"$RDMNET" info "$WORK/rdmnet_default.pth"
echo "model: $WORK/rdmnet_default.pth (copy to rdmnet_core/weights/ to ship it)"
