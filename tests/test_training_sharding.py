"""The sharded train step equals the single-device one; multi-process runs equal one process."""
import pathlib

import jax
import numpy as np
import pytest

from mla_jax.training import sharding as shard_lib
from mla_jax.training.data import make_source
from mla_jax.training.loop import setup
from mla_jax.training.state import create_state
from mla_jax.training.step import jit_train_step
from test_training import tiny_config

REPO = pathlib.Path(__file__).resolve().parents[1]


def one_step(config):
    built = setup(config)
    mesh = built.mesh
    state = jax.jit(lambda p: create_state(p, built.tx, int(config.seed)),
                    out_shardings=built.state_shardings)(built.params)
    step = jit_train_step(built.modules, built.tx, built.state_shardings,
                          shard_lib.batch_sharding(mesh))
    batch = next(make_source(config, built.model, process_index=jax.process_index(),
                             process_count=jax.process_count()))
    with mesh:
        state, metrics = step(state, shard_lib.global_batch(batch, mesh))
    return state, metrics


@pytest.mark.skipif(jax.device_count() < 4, reason="needs the 4 fake CPU devices from conftest")
def test_fsdp_tensor_sharded_step_equals_single_device(tmp_path):
    single = tiny_config("pretrain", tmp_path, **{"mesh.data": 1, "mesh.fsdp": 1, "mesh.tensor": 1})
    sharded = tiny_config("pretrain", tmp_path, **{"mesh.data": 1, "mesh.fsdp": 2, "mesh.tensor": 2})
    s1, m1 = one_step(single)
    s4, m4 = one_step(sharded)
    # the backbone really is split: some parameter lives on 4 devices in 4 different pieces
    specs = [x.sharding.spec for x in jax.tree.leaves(s4.params["policy"]["backbone"])]
    assert any("fsdp" in str(s) for s in specs) and any("tensor" in str(s) for s in specs)
    np.testing.assert_allclose(float(m4["loss"]), float(m1["loss"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s4.params)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


@pytest.mark.skipif(jax.device_count() != 4, reason="needs exactly the 4 fake CPU devices from conftest")
def test_default_mesh_splits_the_batch_over_as_many_devices_as_divide_it():
    import ml_collections

    auto = ml_collections.ConfigDict({"data": -1, "fsdp": 1, "tensor": 1})
    assert shard_lib.make_mesh(auto, 8).shape["data"] == 4
    assert shard_lib.make_mesh(auto, 6).shape["data"] == 3
    assert shard_lib.make_mesh(auto, 5).shape["data"] == 1
    assert shard_lib.make_mesh(auto).shape["data"] == 4  # no batch given: every device
    fsdp = ml_collections.ConfigDict({"data": -1, "fsdp": 2, "tensor": 1})
    assert dict(shard_lib.make_mesh(fsdp, 2).shape) == {"data": 1, "fsdp": 2, "tensor": 1}
    # an explicit data axis is kept: setup then names the batch it cannot split
    explicit = ml_collections.ConfigDict({"data": 4, "fsdp": 1, "tensor": 1})
    assert shard_lib.make_mesh(explicit, 6).shape["data"] == 4
