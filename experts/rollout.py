"""Baseline episodes (PIBT or uniform random) with their trajectories, on the rollout engine.

``baseline_rollout(env, steps)`` returns ``run(params, keys) -> Rollout``: one episode per key
(:func:`env.rollout.reset_episodes`, so the instances are the ones any other policy gets from
the same keys), one jitted :func:`env.rollout.make_rollout` scan. Used by ``separ eval``, the
benchmarks and the tests::

    run = baseline_rollout(env, steps=256, policy="pibt")
    out = run(env.params, jax.random.split(jax.random.key(0), 8))   # 8 environments
    env.metrics(jax.tree.map(lambda x: x[0], out.final))            # episode metrics, env 0

With ``params_batched=True`` the params carry the same leading axis (one map per env, see
:mod:`experts.batching`). Episodes are not reset inside the scan: ``mapf`` episodes that end
early keep stepping with every agent on its goal (PIBT keeps them there), which leaves the
env's metrics unchanged except ``steps``; use ``Rollout.done_step`` for the true length.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from env.environment import Environment
from env.rollout import first_done_step, make_rollout, reset_episodes
from env.types import EnvState
from experts import pibt
from experts.policies import BASELINES, baseline_policy

POLICIES = BASELINES


@struct.dataclass
class Rollout:
    """Result of :func:`baseline_rollout` for B environments."""

    final: EnvState  # every leaf with a leading [B] axis
    done_step: jax.Array  # [B] int32 first step after which ``done`` held (steps if never)
    blocked: jax.Array  # [B] int32 blocked moves over the rollout (== final.collisions summed)
    positions: Optional[jax.Array] = None  # [T + 1, B, N, 2] int32 when record=True
    actions: Optional[jax.Array] = None  # [T, B, N] int32 when record=True
    samples: Optional[EnvState] = None  # [T // k, B, ...] states before steps 0, k, 2k, ... (sample_every=k)
    expert_samples: Optional[pibt.PIBTState] = None  # [T // k, B, N] expert states beside them


def baseline_rollout(env: Environment, steps: int, policy: str = "pibt", params_batched: bool = False,
                     record: bool = False, sample_every: int = 0):
    """A jitted ``run(params, keys) -> Rollout``.

    Args:
      env: the environment (its config is static; its map constants are passed as ``params``).
      steps: T, steps per rollout (static).
      policy: ``pibt`` (the expert) or ``random`` (uniform over the 5 actions).
      params_batched: ``params`` has a leading ``[B]`` axis (one map per environment).
      record: also return every step's positions and actions (memory ``T * B * N``).
      sample_every: k > 0 also returns the whole state every k steps (k must divide T), e.g. to
        time the planner alone on states of a real rollout.
    Returns:
      ``run(params: EnvParams, keys: [B] PRNG keys) -> Rollout``.
    """
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r} (one of {', '.join(POLICIES)})")
    if sample_every and steps % sample_every:
        raise ValueError(f"sample_every={sample_every} must divide steps={steps}")
    actor = baseline_policy(policy, env.num_agents)
    axis = 0 if params_batched else None

    def emit(s):
        out = {"done": s.done, "blocked": jnp.sum(s.info.blocked, axis=-1).astype(jnp.int32)}
        if record:
            out.update(positions=s.state.positions, actions=s.actions)
        if sample_every:
            out.update(state=s.state, expert=s.policy_state)
        return out

    rollout = make_rollout(env, actor, steps, emit=emit, params_axis=axis)

    @jax.jit
    def run(params, keys: jax.Array) -> Rollout:
        start, run_key = reset_episodes(env, actor, keys, params, axis)
        final, trace = rollout(None, params, None, start, run_key)
        out = Rollout(final=final.env, done_step=first_done_step(trace["done"]), blocked=jnp.sum(trace["blocked"], axis=0))
        if record:
            positions = jnp.concatenate([trace["positions"], final.env.positions[None]], axis=0)
            out = out.replace(positions=positions, actions=trace["actions"])
        if sample_every:
            every = lambda x: x[::sample_every]
            out = out.replace(samples=jax.tree.map(every, trace["state"]),
                              expert_samples=jax.tree.map(every, trace["expert"]) if policy == "pibt" else None)
        return out

    return run
