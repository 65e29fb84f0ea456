"""Train MLA: ``python train.py --config configs/sft.py [--config.key=value ...]``.

Examples::

    python train.py --config configs/pretrain.py --config.model.preset=small --config.steps=2000
    python train.py --config configs/sft.py --config.init_from=runs/pretrain
    python train.py --config configs/post.py --config.init_from=runs/sft --config.workdir=runs/post

With no data flags it trains on the rig's demonstrations under ``--config.data.demos_dir``,
making a small default set first if there is none.
"""
import logging

import mla_jax  # noqa: F401  (XLA flags before jax is imported)
from absl import app
from absl import logging as absl_logging
from ml_collections import config_flags

from mla_jax.compile_cache import enable_compile_cache
from mla_jax.errors import report_user_errors
from mla_jax.training.loop import train

_CONFIG = config_flags.DEFINE_config_file("config", "configs/sft.py", "training config file")


log = logging.getLogger("mla_jax.train")


@report_user_errors
def _train() -> int:
    enable_compile_cache()
    result = train(_CONFIG.value)
    log.info("finished at step %d: %s", result["step"], {k: round(v, 5) for k, v in result["metrics"].items()})
    return 0


def main(argv):
    del argv
    # Our own progress at INFO; libraries (orbax, absl, TensorFlow) only when they warn.
    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)
    logging.getLogger("mla_jax").setLevel(logging.INFO)
    return _train()


if __name__ == "__main__":
    app.run(main)
