#!/usr/bin/env bash
# The ladder of evidence that trained policies work in the rig, one rung per call:
#   RUNG=privileged TASK=press_stamp bash scripts/ladder.sh   # object poses in the state, no perception
#   RUNG=full       TASK=lift_fragile bash scripts/ladder.sh  # image, point cloud, tactile, state, text
#   RUNG=full WRIST=1 ... adds the camera on the hand (demonstrations recorded with it)
# Each rung: expert demonstrations (reused when present) -> SFT -> closed-loop evaluation on reset
# keys that no demonstration used, with Wilson 95% intervals. Outputs under $OUT
# (default runs/ladder/<rung>_<task>): train/ (checkpoints, metrics.jsonl), eval/report.json.
# Extra arguments go to train.py (e.g. --config.steps=500). STAGE=post trains with configs/post.py
# (future prediction; pass --config.init_from=an SFT run), EVAL=0 skips the evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNG=${RUNG:-privileged}
TASK=${TASK:-press_stamp}
EPISODES=${EPISODES:-100}
STEPS=${STEPS:-10000}
BATCH=${BATCH:-64}
HORIZON=${HORIZON:-8}
EVAL_EPISODES=${EVAL_EPISODES:-50}
EVAL_BATCH=${EVAL_BATCH:-25}
# The denoiser's output: 'sample' (the clean chunk, clipped to [-1, 1]) scored 48% where 'epsilon',
# the paper's, scored 12% on the same data and budget (README, "Which diffusion target").
PREDICTION=${PREDICTION:-sample}
# DDIM timesteps: 'trailing' ({99, 74, 49, 24}) lifted that to 62%; an epsilon denoiser needs 'leading'.
SPACING=${SPACING:-$([ "$PREDICTION" = epsilon ] && echo leading || echo trailing)}
EMA=${EMA:-0.999}  # the moving average of the weights that evaluation runs (0: none)
# Peak learning rate (warmup + cosine): an MLP denoiser on the privileged state went from 5 / 50
# at 3e-4 to 23 / 50 at 1e-3 on the same batch and steps (README, "The training budget").
LR=${LR:-1e-3}
# The initial diffusion noise's scale the checkpoint records for sampling (config.eval.noise_scale;
# evaluate.py --noise-scale overrides it): 0, deterministic DDIM from zeros, took lift_fragile's
# 3k-step policy from 128 / 150 to 140 / 150 on the same fresh keys (README, "The full rung").
# The rig's demonstrations come from a scripted expert, one action per state, so the samples'
# spread is error; config.py keeps 1 (the paper's sampler) for multimodal human data.
NOISE_SCALE=${NOISE_SCALE:-0}
DEMOS=${DEMOS:-runs/ladder/demos}
OUT=${OUT:-runs/ladder/${RUNG}_${TASK}}

data="$DEMOS/mla_rig_$TASK/1.0.0"
if [ ! -f "$data/dataset_info.json" ]; then
  # ACTION_NOISE="METRES RADIANS": the expert executes noisy actions and its clean ones are
  # recorded (recovery demonstrations, DART; experts.ActionNoise)
  # shellcheck disable=SC2086
  python -m mla_jax.sim.make_demos --task "$TASK" --episodes "$EPISODES" --out "$DEMOS" \
    --action-noise ${ACTION_NOISE:-0 0} $([ "${WRIST:-0}" = 1 ] && echo --wrist-camera)
fi

common=(--config.workdir="$OUT/train" --config.steps="$STEPS" --config.batch_size="$BATCH"
        --config.save_every=500 --config.log_every=50 --config.optimizer.warmup_steps=100
        --config.data.dataset_dirs="$data" --config.data.action_source=recorded --config.data.anchors=all
        --config.model.action_horizon="$HORIZON" --config.model.prediction_type="$PREDICTION"
        --config.model.clip_sample="$([ "$PREDICTION" = epsilon ] && echo False || echo True)"
        --config.model.timestep_spacing="$SPACING" --config.optimizer.ema_decay="$EMA"
        --config.optimizer.learning_rate="$LR" --config.eval.noise_scale="$NOISE_SCALE")
# (importing MuJoCo may print a notice first: the answer is the last line)
arms=$(python -c "from mla_jax.sim.tasks import get_task; print(get_task('$TASK').num_arms)" 2>/dev/null | tail -n 1)
case "$RUNG" in
  privileged)
    # The object poses (xyz + quaternion per task object) ride in the state token; the sequence
    # holds only BOS, text, state and the action tokens. The instruction is one token per word
    # (the rig's word tokenizer) in 12 slots, where the tiny preset's 24 byte slots held only the
    # start of OpenVLA's prompt wrapper.
    objects=$(python -c "import json,sys; print(json.load(open(sys.argv[1])).get('num_objects', 0))" \
              "$data/metadata.json" 2>/dev/null || echo 0)
    if [ "$objects" = "0" ]; then
      echo "$data records no object poses: regenerate it with mla_jax.sim.make_demos" >&2; exit 2
    fi
    rung=(--config.model.preset="${PRESET:-tiny}" --config.model.num_arms="$arms"
          --config.model.state_dim=$((7 * arms + 7 * objects))
          --config.model.modalities="('state',)" --config.inputs="('state',)"
          --config.data.privileged_state=True --config.loss.contrastive_weight=0
          --config.data.tokenizer=rig_words --config.data.prompt=bare --config.model.max_text_len=12) ;;
  full)
    # The token-level contrastive loss at the paper's weight 1 dominated the first 1.5k steps'
    # gradients (global norm 3.5-5 against the diffusion loss's 0.2-0.5, under a clip at 1), so
    # the action loss learned at a fraction of its rate; 0.1 puts the two on one scale.
    # One device: on a 2-core CPU the rig preset's step at batch 32 took 363-411 ms on one device
    # against 403-453 ms split over the two host devices (bench/bench_rung_step.py), where the
    # tiny preset's gains 1.65x from the split (71 vs 43 ms at batch 64).
    # Augmentation (training.augment): a random image shift of up to IMAGE_SHIFT pixels and point
    # jitter of POINT_JITTER metres, so the policy cannot key on the exact pixels and points of
    # its demonstrations (0 turns either off). POINT_POS=hand|world adds a Fourier embedding of each
    # point token's centre (relative to the fingertips, or as it is) to the token.
    rung=(--config.model.preset="${PRESET:-rig}" --config.model.num_arms="$arms"
          --config.loss.contrastive_weight="${CONTRAST:-0.1}" --config.mesh.data="${MESH_DATA:-1}"
          --config.augment.image_shift="${IMAGE_SHIFT:-4}" --config.augment.point_jitter="${POINT_JITTER:-0.001}"
          --config.augment.state_noise="${STATE_NOISE:-0.0}"
          --config.model.point_position_embedding="${POINT_POS:-none}")
    # WRIST=1: the wrist camera as a second image input (its own 16 patch tokens)
    if [ "${WRIST:-0}" = 1 ]; then
      rung+=(--config.model.modalities="('point_cloud','image','wrist_image','tactile','state')")
    fi ;;
  *) echo "unknown RUNG=$RUNG (privileged | full)" >&2; exit 2 ;;
esac

python train.py --config "configs/${STAGE:-sft}.py" "${common[@]}" "${rung[@]}" "$@"
if [ "${EVAL:-1}" != 0 ]; then
  python evaluate.py --checkpoint "$OUT/train" --tasks "$TASK" --episodes "$EVAL_EPISODES" \
    --batch "$EVAL_BATCH" --out "$OUT/eval"
fi
