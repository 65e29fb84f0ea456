#!/usr/bin/env bash
# The paper's ablations on the rig: one policy per variant and task, trained from the same
# demonstrations with the same budget and evaluated on the same fresh reset keys:
#   TASKS=lift_fragile,press_stamp_hidden SFT_STEPS=3000 POST_STEPS=1000 bash scripts/ablations.sh
# Variants (VARIANTS="..."; default all, in this order):
#   full               SFT (token-level contrastive loss) then post-training (future image, point
#                      cloud and tactile at the next keyframe), every input
#   no_tactile         the same without the tactile input (and its future loss)
#   no_point_cloud     without the point cloud (and its future loss)
#   image_only         neither: image, state and instruction (2D only)
#   scene_contrastive  image-level instead of token-level contrastive alignment
#   no_contrastive     no contrastive loss in either stage
#   sft_only           no future prediction: the post stage with the three future losses off
#   adjacent_future    the future losses' targets at the next frame instead of the next keyframe
# full, sft_only and adjacent_future differ only in their post stage, so they share one SFT run
# (full's, $OUT/<task>/full/sft): each pair of them differs in the one loss it ablates, and the
# table costs six SFT runs instead of eight. Every stage is scripts/ladder.sh's full rung with
# scripts/rig_policy.sh's settings (BATCH=64, IMAGE_SHIFT=0, POINT_JITTER=0, POINT_POS=hand; they
# and LR, EMA, ... pass through); the demonstrations are made once per task under $OUT/demos
# (EPISODES of them).
# Outputs: $OUT/<task>/<variant>/{sft/train,train,eval}, and per task the table and bar chart
# $OUT/<task>/ablations.{md,png} (python -m mla_jax.evaluation.ablations). A variant whose
# evaluation report exists is not retrained, so the script can be rerun after an interruption
# (an interrupted stage resumes from its last checkpoint). Extra arguments go to every train.py run.
set -euo pipefail
cd "$(dirname "$0")/.."
TASKS=${TASKS:-lift_fragile,press_stamp_hidden}
VARIANTS=${VARIANTS:-full no_tactile no_point_cloud image_only scene_contrastive no_contrastive sft_only adjacent_future}
SFT_STEPS=${SFT_STEPS:-3000}
POST_STEPS=${POST_STEPS:-1000}
POST_LR=${POST_LR:-3e-4}  # the post stage fine-tunes a trained policy (the SFT stage: LR, default 1e-3)
OUT=${OUT:-runs/ablations}
export RUNG=full DEMOS=${DEMOS:-$OUT/demos}
export BATCH=${BATCH:-64} IMAGE_SHIFT=${IMAGE_SHIFT:-0} POINT_JITTER=${POINT_JITTER:-0} POINT_POS=${POINT_POS:-hand}

IFS=',' read -ra tasks <<< "$TASKS"
for task in "${tasks[@]}"; do
  for variant in $VARIANTS; do
    run="$OUT/$task/$variant"
    [ -f "$run/eval/report.json" ] && continue
    sft=() post=() contrast=${CONTRAST:-0.1} sft_run="$run/sft"
    case "$variant" in
      full) ;;
      sft_only) sft_run="$OUT/$task/full/sft"
                post=(--config.loss.future_image_weight=0 --config.loss.future_point_cloud_weight=0
                      --config.loss.future_tactile_weight=0) ;;
      adjacent_future) sft_run="$OUT/$task/full/sft" post=(--config.data.keyframe_mode=dense) ;;
      no_tactile) sft=(--config.inputs="('image','point_cloud','state')")
                  post=(--config.loss.future_tactile_weight=0) ;;
      no_point_cloud) sft=(--config.inputs="('image','tactile','state')")
                      post=(--config.loss.future_point_cloud_weight=0) ;;
      image_only) sft=(--config.inputs="('image','state')")
                  post=(--config.loss.future_point_cloud_weight=0 --config.loss.future_tactile_weight=0) ;;
      scene_contrastive) sft=(--config.loss.contrastive_level=scene) ;;
      no_contrastive) contrast=0 ;;
      *) echo "unknown variant $variant (see the header of $0)" >&2; exit 2 ;;
    esac
    if [ ! -d "$sft_run/train/checkpoints/$SFT_STEPS" ]; then  # a shared SFT run is trained once
      TASK="$task" OUT="$sft_run" STEPS="$SFT_STEPS" CONTRAST="$contrast" EVAL=0 bash scripts/ladder.sh "${sft[@]}" "$@"
    fi
    TASK="$task" OUT="$run" STEPS="$POST_STEPS" LR="$POST_LR" CONTRAST="$contrast" STAGE=post bash scripts/ladder.sh \
      --config.init_from="$sft_run/train" "${sft[@]}" "${post[@]}" "$@"
  done
  # shellcheck disable=SC2086
  python -m mla_jax.evaluation.ablations "$OUT/$task" --variants "$(echo $VARIANTS | tr ' ' ',')"
done
