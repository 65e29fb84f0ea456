#!/usr/bin/env bash
# The paper's ablations on the rig: one policy per variant and task, trained from the same
# demonstrations with the same budget and evaluated on the same fresh reset keys:
#   TASKS=press_stamp_hidden,wipe_board_hidden SFT_STEPS=6000 POST_STEPS=2000 bash scripts/ablations.sh
# Variants (VARIANTS="..."; default all, in this order):
#   full               SFT (token-level contrastive loss) then post-training (future image, point
#                      cloud and tactile at the next keyframe), every input
#   no_tactile         the same without the tactile input (and its future loss)
#   no_point_cloud     without the point cloud (and its future loss)
#   image_only         neither: image, state and instruction (2D only)
#   scene_contrastive  image-level instead of token-level contrastive alignment
#   no_contrastive     no contrastive loss in either stage
#   sft_only           no future prediction: SFT for SFT_STEPS + POST_STEPS
#   adjacent_future    the future losses' targets at the next frame instead of the next keyframe
# Every stage is scripts/ladder.sh's full rung (its settings: BATCH, LR, POINT_POS, IMAGE_SHIFT, ...
# pass through); the demonstrations are made once per task under $OUT/demos (EPISODES of them).
# Outputs: $OUT/<task>/<variant>/{sft/train,train,eval}, and per task the table and bar chart
# $OUT/<task>/ablations.{md,png} (python -m mla_jax.evaluation.ablations). A variant whose
# evaluation report exists is not retrained, so the script can be rerun after an interruption
# (an interrupted stage resumes from its last checkpoint). Extra arguments go to every train.py run.
set -euo pipefail
cd "$(dirname "$0")/.."
TASKS=${TASKS:-press_stamp_hidden,wipe_board_hidden}
VARIANTS=${VARIANTS:-full no_tactile no_point_cloud image_only scene_contrastive no_contrastive sft_only adjacent_future}
SFT_STEPS=${SFT_STEPS:-6000}
POST_STEPS=${POST_STEPS:-2000}
OUT=${OUT:-runs/ablations}
export RUNG=full DEMOS=${DEMOS:-$OUT/demos}

IFS=',' read -ra tasks <<< "$TASKS"
for task in "${tasks[@]}"; do
  for variant in $VARIANTS; do
    run="$OUT/$task/$variant"
    [ -f "$run/eval/report.json" ] && continue
    sft=() post=() contrast=${CONTRAST:-0.1}
    case "$variant" in
      full | sft_only) ;;
      no_tactile) sft=(--config.inputs="('image','point_cloud','state')")
                  post=(--config.loss.future_tactile_weight=0) ;;
      no_point_cloud) sft=(--config.inputs="('image','tactile','state')")
                      post=(--config.loss.future_point_cloud_weight=0) ;;
      image_only) sft=(--config.inputs="('image','state')")
                  post=(--config.loss.future_point_cloud_weight=0 --config.loss.future_tactile_weight=0) ;;
      scene_contrastive) sft=(--config.loss.contrastive_level=scene) ;;
      no_contrastive) contrast=0 ;;
      adjacent_future) post=(--config.data.keyframe_mode=dense) ;;
      *) echo "unknown variant $variant (see the header of $0)" >&2; exit 2 ;;
    esac
    if [ "$variant" = sft_only ]; then
      TASK="$task" OUT="$run" STEPS=$((SFT_STEPS + POST_STEPS)) CONTRAST="$contrast" bash scripts/ladder.sh "$@"
      continue
    fi
    TASK="$task" OUT="$run/sft" STEPS="$SFT_STEPS" CONTRAST="$contrast" EVAL=0 bash scripts/ladder.sh "${sft[@]}" "$@"
    TASK="$task" OUT="$run" STEPS="$POST_STEPS" CONTRAST="$contrast" STAGE=post bash scripts/ladder.sh \
      --config.init_from="$run/sft/train" "${sft[@]}" "${post[@]}" "$@"
  done
  # shellcheck disable=SC2086
  python -m mla_jax.evaluation.ablations "$OUT/$task" --variants "$(echo $VARIANTS | tr ' ' ',')"
done
