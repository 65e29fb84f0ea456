"""A trained policy as its users run it: the checkpoint's weights, model config, tokenizer and the
normalization bounds of one dataset, plus how it was trained to be executed.

``load_policy_bundle`` is the one place a checkpoint becomes a runnable policy; the closed-loop
evaluator (``evaluate.py``), the policy server (``mla_jax.serving``) and the benches all use it.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Optional

from mla_jax.data.normalization import Bounds, DatasetStatistics
from mla_jax.model.config import MLAConfig
from mla_jax.sim.rlds_writer import dataset_name


@dataclasses.dataclass(frozen=True)
class PolicyBundle:
    """What running a policy needs from a checkpoint."""

    config: MLAConfig
    params: dict
    action_bounds: Optional[Bounds]
    state_bounds: Optional[Bounds]
    tokenizer: object  # mla_jax.tokenizers.TextTokenizer
    inputs: Optional[tuple] = None  # modalities it was trained on (None: all of config.modalities)
    execute_steps: int = 1  # actions of each predicted chunk executed before the next call
    noise_scale: float = 1.0  # the initial diffusion noise's scale (model.policy.sample_actions)
    privileged_state: bool = False  # trained with the object poses appended to its state
    action_source: str = ""  # what its actions are: 'keyframe' | 'recorded' ('' unknown; see resolve_execution)
    dataset: str = ""  # whose normalization statistics it runs with ('' when the checkpoint has none)
    ema: bool = False  # whether params are the moving average of the weights

    @property
    def used_inputs(self) -> tuple:
        """The modalities the policy both has slots for and was trained on."""
        fed = self.inputs if self.inputs is not None else self.config.modalities
        return tuple(m for m in self.config.modalities if m in fed)


def resolve_execute_steps(execute_steps: Optional[int], action_horizon: int) -> int:
    """The k actions of an H-step chunk to execute per call: ``execute_steps`` (0 or None: H // 2,
    at least 1), checked to lie in [1, H]."""
    k = int(execute_steps or max(1, action_horizon // 2))
    if not 1 <= k <= action_horizon:
        raise ValueError(f"execute_steps={k} must be in [1, action_horizon={action_horizon}]")
    return k


def choose_statistics(stats: Optional[Mapping[str, DatasetStatistics]], checkpoint, *, dataset: str = "",
                      task: str = "") -> tuple[str, Optional[DatasetStatistics]]:
    """(name, statistics) of the dataset whose normalization the policy runs with.

    ``dataset`` names it outright; else the rig dataset of ``task`` (``mla_rig_<task>``) when the
    checkpoint trained on it; else the only one there is. Several and no way to choose raises
    ``CheckpointError`` listing them.
    """
    from mla_jax.training.checkpoints import CheckpointError

    stats = dict(stats or {})
    if dataset:
        if dataset not in stats:
            raise CheckpointError(f"checkpoint {checkpoint} has statistics for {sorted(stats)}, not {dataset!r}")
        return dataset, stats[dataset]
    if task and dataset_name(task) in stats:
        return dataset_name(task), stats[dataset_name(task)]
    if len(stats) > 1:
        what = f"none for task {task!r}" if task else "choose one by its dataset name"
        raise CheckpointError(f"checkpoint {checkpoint} has statistics for {sorted(stats)}: {what}")
    return next(iter(stats.items()), ("", None))


def load_policy_bundle(checkpoint, *, dataset: str = "", task: str = "", ema: bool = True) -> PolicyBundle:
    """A training workdir (its latest checkpoint) or one ``checkpoints/<step>`` folder -> PolicyBundle.

    ``dataset`` / ``task`` choose the normalization statistics (``choose_statistics``); ``ema``
    runs the moving average of the weights when the run kept one.
    """
    from mla_jax.training.checkpoints import CheckpointError, load_policy_checkpoint

    ckpt = load_policy_checkpoint(checkpoint, ema=ema)
    if ckpt.tokenizer is None:
        raise CheckpointError(f"checkpoint {checkpoint} carries no text tokenizer")
    name, chosen = choose_statistics(ckpt.statistics, checkpoint, dataset=dataset, task=task)
    return PolicyBundle(
        config=ckpt.config,
        params=ckpt.params,
        action_bounds=None if chosen is None else chosen.action,
        state_bounds=None if chosen is None else chosen.state,
        tokenizer=ckpt.tokenizer,
        inputs=ckpt.inputs,
        execute_steps=resolve_execute_steps(ckpt.execute_steps, ckpt.config.action_horizon),
        noise_scale=ckpt.noise_scale,
        privileged_state=ckpt.privileged_state,
        action_source=ckpt.action_source,
        dataset=name,
        ema=bool(ckpt.ema),
    )


__all__ = ["PolicyBundle", "choose_statistics", "load_policy_bundle", "resolve_execute_steps"]
