"""Training configuration: one ``ml_collections.ConfigDict`` per stage, plus the model it builds.

The three stages differ only in which inputs they feed and which losses they add:

* ``pretrain``: image + language + state, diffusion loss.
* ``sft``: + point cloud and tactile, + token-level contrastive loss.
* ``post``: + future (next-keyframe) image / point-cloud / tactile prediction.

Every stage keeps all of the model's modality slots in the sequence (an input a stage does not
feed is zero tokens with a mask, the paper's reserved tokens), so the token layout and the
backbone's parameters are identical across stages and ``init_from`` carries them over.
"""
from __future__ import annotations

import ml_collections

from mla_jax.errors import ConfigError
from mla_jax.training.augment import AugmentConfig

from mla_jax.model.config import MODALITIES, MLAConfig, mla_config

STAGES = ("pretrain", "sft", "post")
# The wrist camera is fed wherever the main camera is (it takes effect only in a model whose
# config.model.modalities lists it).
STAGE_INPUTS = {
    "pretrain": ("image", "wrist_image", "state"),
    "sft": ("image", "wrist_image", "point_cloud", "tactile", "state"),
    "post": ("image", "wrist_image", "point_cloud", "tactile", "state"),
}


def default_config(stage: str) -> ml_collections.ConfigDict:
    """The defaults of ``stage`` ('pretrain' | 'sft' | 'post'); override with ``--config.x=y``."""
    if stage not in STAGES:
        raise ConfigError(f"unknown training stage {stage!r}; choose one of {STAGES}")
    c = ml_collections.ConfigDict()
    c.stage = stage
    c.seed = 0
    c.steps = 2000
    c.batch_size = 8
    c.workdir = f"runs/{stage}"
    c.init_from = ""  # a previous stage's workdir or checkpoint step dir
    c.resume = True  # continue from the workdir's latest checkpoint if there is one
    c.log_every = 10
    c.save_every = 500
    c.keep_checkpoints = 3
    c.progress_bar = True

    c.model = ml_collections.ConfigDict()
    c.model.preset = "small"
    c.model.dtype = "float32"  # compute dtype: 'float32' | 'bfloat16'
    c.model.param_dtype = "float32"
    c.model.remat = False
    c.model.num_arms = 1
    c.model.action_horizon = 1
    c.model.state_dim = 0  # 0: 7 per arm; privileged policies add 7 per task object
    c.model.max_text_len = 0  # instruction slots in the sequence; 0: the preset's
    # token groups in the sequence; () keeps the paper's four (point_cloud, image, tactile, state);
    # add 'wrist_image' for the camera on the hand (make_demos --wrist-camera records it). Unlike
    # `inputs` (which masks a fed-nothing modality but keeps its slots) this removes the slots and
    # their tokenizer.
    c.model.modalities = ()
    c.model.feature_block = 0  # 0: the preset's contrastive block
    # What the denoiser outputs: 'epsilon' (the paper's), 'sample' (the clean chunk; far more precise
    # with n = 4 DDIM steps on the rig, see README) or 'v_prediction'; clip_sample clips the x0 estimate to [-1, 1].
    c.model.prediction_type = "epsilon"
    c.model.clip_sample = False
    # DDIM timesteps at sampling: 'leading' ({75, 50, 25, 0}, the paper's), 'trailing' ({99, 74, 49, 24}) or 'iddpm'
    c.model.timestep_spacing = "leading"
    # 'none' (the paper's point tokenizer), 'world' or 'hand': Fourier features of each point token's
    # centre (in the input frame, or relative to the fingertips) embedded and added to the token
    c.model.point_position_embedding = "none"

    c.inputs = STAGE_INPUTS[stage]

    c.loss = ml_collections.ConfigDict()
    c.loss.diffusion_repeats = 4
    # True: encode the prefix once and run the r noisy suffixes on its KV cache (policy.forward_shared);
    # False: tile the observation r times through the full sequence (same losses, ~r x the prefix work)
    c.loss.shared_prefix = True
    c.loss.diffusion_weight = 1.0
    c.loss.contrastive_weight = 1.0 if stage in ("sft", "post") else 0.0
    c.loss.temperature = 0.07
    c.loss.img_pc_form = "per_sample"  # | 'symmetric_batch' (released code)
    c.loss.combine = "sum"  # | 'official': img_pc + (tac_img + tac_pc) / 2
    c.loss.contrastive_level = "token"  # | 'scene' (image-level ablation)
    future = 1.0 if stage == "post" else 0.0
    c.loss.future_image_weight = future
    c.loss.future_point_cloud_weight = future
    c.loss.future_tactile_weight = future
    # > 0: an auxiliary loss that reads the task objects' positions off the backbone's prefix states
    # (model.heads.ObjectPositionHead; the dataset must record observation/object_pose): a training
    # signal that makes the perception tokens locate the objects. Off in the paper's recipe.
    c.loss.object_position_weight = 0.0
    c.loss.num_objects = 0  # objects per task (the rig datasets' metadata.json 'num_objects')
    c.loss.pc_num_groups = 0  # 0: num_points // 16 (Point-MAE patches of the target cloud)
    c.loss.pc_group_size = 16

    # Observation augmentation in the train step (training.augment): a random image shift of up to
    # image_shift pixels (intrinsics moved along), Gaussian point jitter (metres) and state noise
    # (normalized units). Off by default; scripts/ladder.sh's full rung sets them.
    c.augment = ml_collections.ConfigDict()
    c.augment.image_shift = 0
    c.augment.point_jitter = 0.0
    c.augment.state_noise = 0.0

    c.heads = ml_collections.ConfigDict()
    c.heads.out_dim = 256
    c.decoders = ml_collections.ConfigDict()
    c.decoders.width = 128
    c.decoders.num_layers = 4
    c.decoders.num_heads = 4

    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.learning_rate = 3e-4
    c.optimizer.schedule = "warmup_cosine"  # | 'constant' | 'cosine'
    c.optimizer.warmup_steps = 100
    c.optimizer.min_lr_ratio = 0.1
    c.optimizer.weight_decay = 0.0
    c.optimizer.b1 = 0.9
    c.optimizer.b2 = 0.999
    c.optimizer.grad_clip = 1.0
    # > 0: keep an exponential moving average of the weights (warmed up, see training.state.ema_decay_at),
    # saved beside them; evaluation then runs the average.
    c.optimizer.ema_decay = 0.0
    c.optimizer.freeze = ""  # regex over '/'-joined parameter paths, e.g. 'policy/.*image_tokenizer'

    c.data = ml_collections.ConfigDict()
    c.data.synthetic = False  # random batches, for tests of the training machinery only
    c.data.dataset_dirs = ""  # comma-separated TFDS dirs; empty: the rig's demonstrations
    c.data.demos_dir = "~/.cache/mla_jax/demos"
    c.data.demo_tasks = ""  # comma-separated rig tasks for the default demo set; empty: all
    c.data.demo_episodes = 20  # per task, when the default set has to be made
    c.data.shuffle_buffer = 1000
    # '' keeps each dataset's registry default (the rig: keyframe actions at keyframe anchors);
    # 'recorded' + 'all' trains a per-control-step policy on the demonstrations' own actions
    c.data.action_source = ""  # '' | 'recorded' | 'keyframe'
    c.data.anchors = ""  # '' | 'keyframes' | 'all'
    # the keyframe rule (data.keyframes): '' each dataset's default ('rig' for the rig's), 'peract',
    # 'rig', or 'dense' (every frame: the future losses' 'adjacent frames' ablation)
    c.data.keyframe_mode = ""
    # keep processed samples in memory after the first epoch: 'auto' (datasets under 2 GB on disk),
    # 'on' or 'off'
    c.data.cache_samples = "auto"
    c.data.action_bounds = ""  # '' (each dataset's default: min/max for the rig) | 'quantile' | 'minmax'
    # normalization from a file instead of the data: a checkpoint's or OpenVLA's dataset_statistics.json,
    # or openpi's norm_stats.json (e.g. to fine-tune with a deployed policy's normalization)
    c.data.statistics_file = ""
    # leave out episodes that fail their checks (counted in the log) instead of stopping at the first
    c.data.skip_bad_episodes = False
    c.data.privileged_state = False  # append the rig's object poses to the state (no perception needed)
    # '': the preset's ('bare' for the rig preset, else 'openvla'); 'openvla': "In: What action should
    # the robot take to ...?\nOut:"; 'bare': the instruction alone
    c.data.prompt = ""
    # 'bytes' | 'rig_words' (one id per word of the rig's instructions) | a SentencePiece .model file;
    # '': the preset's ('rig_words' for the rig preset, else 'bytes', which fits the tiny/small vocabulary)
    c.data.tokenizer = ""

    # How the trained policy runs in closed loop (read back from the checkpoint by evaluate.py):
    # each call predicts model.action_horizon actions and executes the first execute_steps of them.
    c.eval = ml_collections.ConfigDict()
    c.eval.execute_steps = 0  # 0: action_horizon // 2 (at least 1)
    # the initial diffusion noise's scale when sampling actions (model.policy.sample_actions):
    # 1 draws as trained (the paper's sampler: right for multimodal data, e.g. human teleoperation),
    # 0 runs DDIM deterministically from zeros (the rig's scripts: a scripted expert's data has one
    # action per state, and the samples' spread around it is error)
    c.eval.noise_scale = 1.0

    c.mesh = ml_collections.ConfigDict()
    c.mesh.data = -1  # -1: all devices left after fsdp and tensor (as many as split the batch evenly)
    c.mesh.fsdp = 1
    c.mesh.tensor = 1

    c.distributed = ml_collections.ConfigDict()
    c.distributed.enabled = False  # also turned on by JAX_COORDINATOR_ADDRESS in the environment
    c.distributed.coordinator_address = ""
    c.distributed.num_processes = 1
    c.distributed.process_id = 0
    return c


def object_position_objects(config: ml_collections.ConfigDict) -> int:
    """The objects the auxiliary object-position loss predicts: ``config.loss.num_objects`` when
    ``config.loss.object_position_weight`` > 0, else 0 (the loss is off). Raises ``ValueError``
    when the loss is on and ``num_objects`` is not set."""
    if float(config.loss.get("object_position_weight", 0.0)) <= 0:
        return 0
    objects = int(config.loss.get("num_objects", 0))
    if objects < 1:
        raise ValueError("config.loss.object_position_weight > 0 needs config.loss.num_objects >= 1 "
                         "(the task's objects; the rig datasets' metadata.json says 'num_objects')")
    return objects


def model_config(config: ml_collections.ConfigDict) -> MLAConfig:
    """The :class:`MLAConfig` a training config describes."""
    m = config.model
    llama = {"dtype": m.dtype, "param_dtype": m.param_dtype, "remat": bool(m.remat)}
    if m.feature_block:
        llama["feature_block"] = int(m.feature_block)
    extra = {"state_dim": int(m.state_dim)} if m.get("state_dim") else {}
    if m.get("max_text_len"):
        extra["max_text_len"] = int(m.max_text_len)
    if m.get("modalities"):
        extra["modalities"] = tuple(m.modalities)
    extra["prediction_type"] = str(m.get("prediction_type", "epsilon"))
    extra["clip_sample"] = bool(m.get("clip_sample", False))
    extra["timestep_spacing"] = str(m.get("timestep_spacing", "leading"))
    extra["point_position_embedding"] = str(m.get("point_position_embedding", "none"))
    return mla_config(m.preset, llama_overrides=llama, num_arms=int(m.num_arms),
                      action_horizon=int(m.action_horizon), **extra)


def validate(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming the offending key for settings that cannot work together."""
    if config.stage not in STAGES:
        raise ConfigError(f"config.stage={config.stage!r}; choose one of {STAGES}")
    unknown = [i for i in config.inputs if i not in MODALITIES]
    if unknown:
        raise ConfigError(f"config.inputs has unknown modalities {unknown}; known: {MODALITIES}")
    if config.loss.diffusion_repeats < 1:
        raise ConfigError(f"config.loss.diffusion_repeats must be >= 1, got {config.loss.diffusion_repeats}")
    if not isinstance(config.loss.get("shared_prefix", True), bool):
        raise ConfigError(f"config.loss.shared_prefix must be True or False, got {config.loss.shared_prefix!r}")
    if config.optimizer.schedule not in ("constant", "cosine", "warmup_cosine"):
        raise ConfigError(f"config.optimizer.schedule={config.optimizer.schedule!r}")
    if not 0.0 <= float(config.optimizer.get("ema_decay", 0.0)) < 1.0:
        raise ConfigError(f"config.optimizer.ema_decay={config.optimizer.ema_decay!r} must be in [0, 1) (0: no average)")
    AugmentConfig.from_config(config)  # raises ConfigError naming the bad config.augment key
    if config.steps < 1 or config.batch_size < 1:
        raise ConfigError(f"config.steps ({config.steps}) and config.batch_size ({config.batch_size}) must be >= 1")
    if config.data.action_source not in ("", "recorded", "keyframe"):
        raise ConfigError(f"config.data.action_source={config.data.action_source!r}; '', 'recorded' or 'keyframe'")
    if config.data.anchors not in ("", "keyframes", "all"):
        raise ConfigError(f"config.data.anchors={config.data.anchors!r}; '', 'keyframes' or 'all'")
    from mla_jax.data.config import KEYFRAME_MODES

    mode = config.data.get("keyframe_mode", "")
    if mode and mode not in KEYFRAME_MODES:
        raise ConfigError(f"config.data.keyframe_mode={mode!r}; '' or one of {', '.join(KEYFRAME_MODES)}")
    h, k = int(config.model.action_horizon), int(config.eval.execute_steps)
    if h < 1 or not 0 <= k <= h:
        raise ConfigError(f"config.eval.execute_steps={k} must be in [0, config.model.action_horizon={h}] "
                         "(0: half the horizon)")
    noise_scale = float(config.eval.get("noise_scale", 1.0))
    if not 0.0 <= noise_scale <= 1.0:
        raise ConfigError(f"config.eval.noise_scale={noise_scale!r} must be in [0, 1] (1: the trained sampler)")
    if config.model.dtype not in ("float32", "bfloat16"):
        raise ConfigError(f"config.model.dtype={config.model.dtype!r}; 'float32' or 'bfloat16'")
