"""Device mesh, multi-host start-up and the placement of train state and batches.

The backbone's parameters follow the model's logical-axis rules (:mod:`mla_jax.model.sharding`);
the heads and decoders, small and unannotated, are replicated. Optimizer moments take the
sharding of the parameter they belong to. Batches are split along their leading axis over
the ('data', 'fsdp') mesh axes.
"""
from __future__ import annotations

import logging
import os
from typing import Any

import jax
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mla_jax.model import sharding as model_sharding

log = logging.getLogger(__name__)
BATCH_AXES = ("data", "fsdp")


def maybe_initialize_distributed(dist) -> bool:
    """Calls ``jax.distributed.initialize`` when ``dist.enabled`` or JAX_COORDINATOR_ADDRESS is set."""
    address = dist.coordinator_address or os.environ.get("JAX_COORDINATOR_ADDRESS", "")
    if not (dist.enabled or address):
        return False
    if not address:
        raise ValueError("config.distributed.enabled needs config.distributed.coordinator_address "
                         "(or JAX_COORDINATOR_ADDRESS), e.g. 'host0:1234'")
    num = int(os.environ.get("JAX_NUM_PROCESSES", dist.num_processes))
    pid = int(os.environ.get("JAX_PROCESS_ID", dist.process_id))
    # Cross-process collectives on CPU go through gloo (no effect on accelerator backends). Set
    # before anything initializes a backend.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=address, num_processes=num, process_id=pid)
    log.info("jax.distributed: process %d of %d, %d global devices", jax.process_index(),
             jax.process_count(), jax.device_count())
    return True


def make_mesh(mesh_config, batch_size: int | None = None) -> Mesh:
    """('data', 'fsdp', 'tensor') mesh over the devices; ``data = -1`` takes what is left.

    With ``data = -1`` and a ``batch_size`` in a single process, the data axis is the largest
    that splits the batch evenly (a batch of 6 on 4 devices trains on 3), so the default mesh
    never refuses a batch size; the devices left out are logged.
    """
    fsdp, tensor = int(mesh_config.fsdp), int(mesh_config.tensor)
    n = jax.device_count()
    data = int(mesh_config.data)
    if data == -1:
        if n % (fsdp * tensor):
            raise ValueError(f"config.mesh: fsdp*tensor={fsdp * tensor} does not divide {n} devices")
        data = n // (fsdp * tensor)
        if batch_size and jax.process_count() == 1:
            fitting = max(d for d in range(1, data + 1) if batch_size % (d * fsdp) == 0)
            if fitting < data:
                log.info("config.mesh.data=-1: batch %d splits over %d of %d data shards", batch_size, fitting, data)
            data = fitting
    return model_sharding.make_mesh(data=data, fsdp=fsdp, tensor=tensor)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def param_shardings(boxed_params: Any, mesh: Mesh) -> Any:
    """NamedSharding tree of the (unboxed) parameters; unannotated leaves are replicated."""
    return model_sharding.param_shardings(boxed_params, mesh)


def state_shardings(abstract_state, param_sharding_tree: Any, tx, mesh: Mesh):
    """Shardings for a whole :class:`TrainState`: optimizer moments follow their parameter."""
    replicated = NamedSharding(mesh, PartitionSpec())
    opt = optax.tree_map_params(
        tx, lambda _, s: s, abstract_state.opt_state, param_sharding_tree,
        transform_non_params=lambda _: replicated,
        is_leaf=lambda x: isinstance(x, NamedSharding))
    # Masked-out (frozen) branches hold no arrays; anything left that is not a sharding replicates.
    opt = jax.tree.map(lambda s: s if isinstance(s, NamedSharding) else replicated, opt,
                       is_leaf=lambda x: isinstance(x, NamedSharding))
    ema = None if abstract_state.ema_params is None else param_sharding_tree
    return abstract_state.replace(step=replicated, params=param_sharding_tree, opt_state=opt,
                                  rng=replicated, ema_params=ema)


def global_batch(batch: Any, mesh: Mesh) -> Any:
    """Host-local numpy batch -> global jax.Array batch sharded over the batch axes.

    Each process passes its own slice (its share of the global batch, in process order).
    """
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)
