#!/usr/bin/env bash
# The end-to-end recipe on the small preset: demonstrations -> SFT -> post-train -> evaluate,
# once with every input and once without tactile (the ablation the paper's claim rests on).
#   TASK=lift_fragile EPISODES=100 SFT_STEPS=150 POST_STEPS=50 bash scripts/recipe.sh
# Outputs under $OUT (default runs/recipe_$TASK): demos/, {full,no_tactile}/{sft,post,eval}/.
# The policy is trained per control step on the demonstrations' own actions (anchors at every
# frame), which is what the closed-loop evaluator executes at 10 Hz.
set -euo pipefail
cd "$(dirname "$0")/.."
TASK=${TASK:-lift_fragile}
EPISODES=${EPISODES:-100}
SFT_STEPS=${SFT_STEPS:-150}
POST_STEPS=${POST_STEPS:-50}
BATCH=${BATCH:-4}
EVAL_EPISODES=${EVAL_EPISODES:-20}
OUT=${OUT:-runs/recipe_$TASK}
DEMOS=${DEMOS:-$OUT/demos}
VARIANTS=${VARIANTS:-full no_tactile}

data="$DEMOS/mla_rig_$TASK/1.0.0"
if [ ! -f "$data/dataset_info.json" ]; then
  python -m mla_jax.sim.make_demos --task "$TASK" --episodes "$EPISODES" --out "$DEMOS"
fi

common=(--config.batch_size="$BATCH" --config.data.dataset_dirs="$data"
        --config.data.action_source=recorded --config.data.anchors=all
        --config.optimizer.warmup_steps=20 --config.log_every=10)
for variant in $VARIANTS; do
  case "$variant" in
    full) inputs="('image','point_cloud','tactile','state')" ;;
    no_tactile) inputs="('image','point_cloud','state')" ;;
    *) echo "unknown variant $variant (full | no_tactile)" >&2; exit 2 ;;
  esac
  run="$OUT/$variant"
  python train.py --config configs/sft.py "${common[@]}" --config.inputs="$inputs" \
    --config.steps="$SFT_STEPS" --config.save_every="$SFT_STEPS" --config.workdir="$run/sft"
  python train.py --config configs/post.py "${common[@]}" --config.inputs="$inputs" \
    --config.steps="$POST_STEPS" --config.save_every="$POST_STEPS" --config.workdir="$run/post" \
    --config.init_from="$run/sft"
  python evaluate.py --checkpoint "$run/post" --tasks "$TASK" --episodes "$EVAL_EPISODES" \
    --batch "$EVAL_EPISODES" --out "$run/eval"
done
python evaluate.py --expert --tasks "$TASK" --episodes "$EVAL_EPISODES" --batch "$EVAL_EPISODES" --out "$OUT/expert"
