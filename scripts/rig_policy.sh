#!/usr/bin/env bash
# A multisensory rig policy from scratch, the full rung's recipe in one command:
#   TASK=lift_fragile bash scripts/rig_policy.sh [extra --config.x=y overrides for train.py]
# 1. EPISODES expert demonstrations and SFT_STEPS of SFT on them (scripts/ladder.sh, RUNG=full:
#    image, point cloud, tactile, state and text into the rig preset), evaluated on fresh keys;
# 2. ROUNDS rounds of expert takeover (scripts/takeover.sh; default none): the latest policy
#    drives, the scripted expert takes over and finishes its episodes, and ROUND_STEPS more steps
#    train on the demonstrations and every round's takeovers; each round is evaluated the same way.
# Outputs under OUT: demos/, sft/, round<N>/ (each with train/ and eval/report.json). A killed
# run picks up where it stopped when called again with the same settings (finished demonstrations
# and takeovers are kept, training resumes from its last checkpoint).
# The defaults are the settings that took lift_fragile from scratch to 45 / 50 and 83 / 100 on
# fresh keys at the 3k-step checkpoint (sft/train/checkpoints/3000, 52 min) and 37 / 50 and
# 82 / 100 at the end (64 min), with the paper's sampler; sampled deterministically (what the
# ladder's checkpoints now record, NOISE_SCALE=0) 46 / 50 and 94 / 100 at 3k. One takeover round
# after the end lowered it (24 / 50, with the expert's earlier resume rule). On press_stamp
# (TASK=press_stamp ROUNDS=2) it reaches 26 / 50 at 2k steps, 30 / 50 at 4k; the first takeover
# round takes that to 38 / 50 (78 / 100 on other keys, 61 minutes in all), the second to 43 / 50
# (79 / 100 on other keys, about 90 minutes in all). See "The full rung" in the README for what
# each choice was measured against.
set -euo pipefail
cd "$(dirname "$0")/.."
export RUNG=full
export TASK=${TASK:-lift_fragile}
export BATCH=${BATCH:-64}
export IMAGE_SHIFT=${IMAGE_SHIFT:-0}
export POINT_JITTER=${POINT_JITTER:-0}
export POINT_POS=${POINT_POS:-hand}
ROUNDS=${ROUNDS:-0}
OUT=${OUT:-runs/rig_policy_$TASK}
export DEMOS=${DEMOS:-$OUT/demos}

OUT="$OUT/sft" STEPS="${SFT_STEPS:-4000}" bash scripts/ladder.sh "$@"
checkpoint="$OUT/sft/train"
prior=""
for round in $(seq 1 "$ROUNDS"); do
  CKPT="$checkpoint" OUT="$OUT/round$round" STEPS="${ROUND_STEPS:-2000}" SEED=$((round + 1)) PRIOR="$prior" \
    bash scripts/takeover.sh "$@"
  prior="${prior:+$prior,}$OUT/round$round/data/mla_rig_${TASK}_takeover/1.0.0"
  checkpoint="$OUT/round$round/train"
done
echo "policy: $checkpoint (evaluations: $OUT/*/eval/report.json)"
