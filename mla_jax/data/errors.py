"""The one error type of the data pipeline, with the location of the offending value."""
from __future__ import annotations

from typing import Optional

from mla_jax.errors import UserError


class DataError(UserError, ValueError):
    """Malformed or unexpected data, located by dataset, episode, step and key.

    The message always starts with the location so that a failure deep inside a
    ``tf.data`` pipeline (where only the message text survives) still says where it came from.
    """

    def __init__(
        self,
        message: str,
        *,
        dataset: str,
        episode: Optional[str] = None,
        step: Optional[int] = None,
        key: Optional[str] = None,
    ):
        self.dataset = dataset
        self.episode = episode
        self.step = step
        self.key = key
        where = [f"dataset {dataset!r}"]
        if episode is not None:
            where.append(f"episode {episode!r}")
        if step is not None:
            where.append(f"step {step}")
        if key is not None:
            where.append(f"key {key!r}")
        super().__init__(f"[{', '.join(where)}] {message}")
