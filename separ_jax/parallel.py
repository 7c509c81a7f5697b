"""Data-parallel training over devices (SPEC §7): the environment batch is sharded, the rest
replicated, and the compiler inserts the collectives.

The training program is the same XLA program on one device or many. With ``devices = D > 1``
(config key ``devices``; 0 = every local device) the driver lays the training state out on a
one-axis mesh ``("data",)`` of D devices:

* every leaf of the two rollout streams (:class:`separ_jax.train.Actors`: env states, expert
  states, LSTM carries, reset flags; leading axis B = ``num_envs``) is split along B, so each
  device steps, observes, labels and decodes ``B / D`` environments;
* parameters, optimiser state, the PRNG key and the counters are replicated.

The jitted chunk is compiled with exactly these input and output shardings, so the state keeps
its layout from chunk to chunk (one compile per chunk length, as on one device). Everything
that mixes environments — the joint-advantage normalisation, the loss means, the gradient —
is an all-reduce XLA derives from the shardings; the PPO minibatch draws (a permutation of
environments) become gathers across devices. Parameters stay identical on every device because
every device applies the same reduced gradient.

Numerics: the result equals the single-device run up to the order of floating-point
reductions (tested at ``1e-4`` relative on 2 forced host devices); sampled actions use the same
keys, so trajectories agree as long as no logit sits within rounding of a sampling boundary.
Checkpoints gather the state to the host and are independent of D: a run may resume on another
device count.

Multi-host (:mod:`separ_jax.multihost`; ``separ train --coordinator HOST:PORT --num-processes P
--process-id I``, one process per host): after ``jax.distributed.initialize`` ``jax.devices()``
lists every process's devices and the same mesh spans them (``devices = 0``); :func:`shard`
then builds each global array from the host state every process holds alike, each process
filling its own devices' shards. Tested on one host in ``tests/test_multihost.py``: two
processes with one CPU device each (gloo collectives) end with the parameters of one process
on 2 forced CPU devices (``1e-4`` relative asserted; equal in fact). Several real hosts, and
GPUs across hosts, are not tested here.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from env.errors import InputError

AXIS = "data"


def resolve_devices(requested: int, num_envs: int) -> list:
    """The devices to use for ``requested`` (0 = all), checked against ``num_envs``."""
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
