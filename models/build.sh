#!/usr/bin/env bash
# Rebuilds every shipped default model from the motion capture in ../shared/mocap/.
# Usage (from the project root): bash models/build.sh [MOCAP_DIR]
set -euo pipefail
# The iik command of the project's virtual environment when there is one, else the one on PATH.
iik() { if [ -x "$here/../.venv/bin/iik" ]; then "$here/../.venv/bin/iik" "$@"; else command iik "$@"; fi; }
here="$(cd "$(dirname "$0")" && pwd)"
mocap="${1:-$here/../../shared/mocap}"
out="$here"
cmu=("$mocap"/cmu/*.bvh)
dm=("$mocap"/deepmimic/*.bvh)
[ -e "${cmu[0]}" ] || { echo "build.sh: no BVH files in $mocap/cmu" >&2; exit 1; }
[ -e "${dm[0]}" ] || { echo "build.sh: no BVH files in $mocap/deepmimic" >&2; exit 1; }
# What the data's numbers mean (the data sets' documentation; BVH files record neither).
cmu_source=(--units "CMU length units (1 unit = 1/0.45 inch, about 5.64 cm)" --metres-per-unit 0.056444
            --up +Y --forward +Z --data "CMU Graphics Lab Motion Capture Database, subject 131 (BVH conversion by B. Hahne)")
dm_source=(--units metres --metres-per-unit 1 --up +Y --forward +X
           --data "DeepMimic humanoid motions (pybullet), at the scale the DeepMimic environment loads them")

iik train "${cmu[@]}" --skeleton cmu --limb right_leg --chain RightHip,RightKnee,RightAnkle --end-effector RightToe "${cmu_source[@]}" --models-dir "$out"
iik train "${cmu[@]}" --skeleton cmu --limb left_leg --chain LeftHip,LeftKnee,LeftAnkle --end-effector LeftToe "${cmu_source[@]}" --models-dir "$out"
iik train "${cmu[@]}" --skeleton cmu --limb right_arm --chain RightShoulder,RightElbow --end-effector RightWrist "${cmu_source[@]}" --models-dir "$out"
iik train "${cmu[@]}" --skeleton cmu --limb left_arm --chain LeftShoulder,LeftElbow --end-effector LeftWrist "${cmu_source[@]}" --models-dir "$out"
# Hands: shoulder, elbow, wrist and rhand (which sits on the wrist with a zero offset) to the finger
# joint a bone length away, so that the end-effector frame is the hand a VR controller holds.
iik train "${cmu[@]}" --skeleton cmu --limb right_hand --chain RightShoulder,RightElbow,RightWrist,rhand --end-effector RFingers "${cmu_source[@]}" --models-dir "$out"
iik train "${cmu[@]}" --skeleton cmu --limb left_hand --chain LeftShoulder,LeftElbow,LeftWrist,lhand --end-effector LFingers "${cmu_source[@]}" --models-dir "$out"
iik train "${dm[@]}" --skeleton deepmimic --limb right_leg --chain right_hip,right_knee,right_ankle --end-effector end-site "${dm_source[@]}" --models-dir "$out"
iik train "${dm[@]}" --skeleton deepmimic --limb left_leg --chain left_hip,left_knee,left_ankle --end-effector end-site "${dm_source[@]}" --models-dir "$out"
