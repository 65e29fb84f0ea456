"""Serving a trained policy over openpi's websocket protocol: ``python -m mla_jax.serving --checkpoint DIR``.

``policy`` (the checkpoint as a served policy: observation keys, validation, batched inference),
``server`` (the websocket server and its request batcher), ``msgpack_numpy`` (the wire format),
``client`` (a small client of the same protocol), ``rig_client`` (the rig as a remote client).
"""
