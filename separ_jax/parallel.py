"""Data-parallel training over devices (SPEC §7): the environment batch is sharded, the rest
replicated, and the compiler inserts the collectives.

With ``devices = D > 1`` (config key ``devices``; 0 = every device) the driver lays the training
state out on a one-axis mesh ``("data",)`` (:func:`data_mesh`, :func:`shard`): every leaf of
the two rollout streams (:class:`separ_jax.train.Actors`, leading axis B = ``num_envs``) is
split along B, so each device steps, observes, labels and decodes ``B / D`` environments;
parameters, optimiser state, the PRNG key and the counters are replicated. The jitted chunk is
compiled with these shardings, so the layout persists from chunk to chunk; whatever mixes
environments (advantage normalisation, loss means, the gradient) is an all-reduce XLA derives,
and the minibatch draws become gathers across devices.

The result equals the single-device run up to the order of floating-point reductions
(``tests/test_parallel.py``); checkpoints gather the state to the host, so a run may resume on
another device count. Across processes (:mod:`separ_jax.multihost`) the same mesh spans every
process's devices (tested with several processes on one host only).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from env.errors import InputError

AXIS = "data"


def resolve_devices(requested: int, num_envs: int) -> list:
    """The devices to use for ``requested`` (0 = all), checked against ``num_envs``.

    Raises:
      InputError: more devices than available, or ``num_envs`` not divisible by their count.
    """
    available = jax.devices()
    count = len(available) if requested == 0 else requested
    if count > len(available):
        raise InputError(f"config: devices={requested} but only {len(available)} {available[0].platform} "
                         f"device(s) are available (XLA_FLAGS=--xla_force_host_platform_device_count=N "
                         f"makes N CPU devices)")
    if num_envs % count:
        raise InputError(f"config: num_envs ({num_envs}) must be divisible by the number of devices ({count})")
    return available[:count]


def data_mesh(devices: list) -> Mesh:
    """A one-axis mesh named ``"data"`` over ``devices``."""
    return Mesh(np.asarray(devices), (AXIS,))


def runner_shardings(runner, mesh: Mesh):
    """A pytree of :class:`NamedSharding` matching ``runner`` (a :class:`RunnerState`): the
    rollout streams split along their leading (environment) axis, the rest replicated."""
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    every = jax.tree.map(lambda _: replicated, runner)
    streams = jax.tree.map(lambda _: split, (runner.policy, runner.expert))
    return every.replace(policy=streams[0], expert=streams[1])


def shard(runner, mesh: Mesh):
    """``runner`` placed on ``mesh`` with :func:`runner_shardings`."""
    shardings = runner_shardings(runner, mesh)
    if jax.process_count() > 1:  # a mesh over several processes: each fills its own shards
        from separ_jax import multihost

        return multihost.place(runner, shardings)
    return jax.device_put(runner, shardings)
