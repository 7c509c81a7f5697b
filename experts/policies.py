"""The baselines as policies of the rollout engine (:mod:`env.rollout`): PIBT and uniform random.

::

    from env.rollout import make_evaluation
    run = make_evaluation(env, PIBTPolicy(env.num_agents))
    metrics, done_step, _ = run(None, env.params, None, jax.random.split(key, 8))

Neither reads an observation (``observation_fov = None``), so their rollouts never compute one.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp

from env.types import NUM_ACTIONS, EnvState
from experts import pibt

BASELINES = ("pibt", "random")


@dataclasses.dataclass(frozen=True)
class PIBTPolicy:
    """The jittable PIBT expert (:mod:`experts.pibt`); state: its per-episode tie-breaks ``[B, N]``."""

    num_agents: int
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> pibt.PIBTState:
        """Tie-breaks of B fresh episodes from ``keys [B]``."""
        return jax.vmap(pibt.init, in_axes=(0, None))(keys, self.num_agents)

    def act(self, params, env_params, env_states: EnvState, obs, state: pibt.PIBTState, keys: jax.Array,
            params_axis: Optional[int] = None):
        """One PIBT plan per environment: ``(actions [B, N], state, {})``; no randomness."""
        actions, state = jax.vmap(pibt.plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state)
        return actions, state, {}


@dataclasses.dataclass(frozen=True)
class RandomPolicy:
    """Uniform over the five actions (a floor); stateless."""

    num_agents: int
    observation_fov: Optional[int] = None

    def init(self, keys: jax.Array) -> tuple:
        return ()

    def act(self, params, env_params, env_states: EnvState, obs, state, keys: jax.Array,
            params_axis: Optional[int] = None):
        """``(actions [B, N] drawn with the step's second policy key, (), {})``."""
        b = env_states.time.shape[0]
        actions = jax.random.randint(keys[1], (b, self.num_agents), 0, NUM_ACTIONS, dtype=jnp.int32)
        return actions, state, {}


def baseline_policy(name: str, num_agents: int):
    """``pibt`` (alias ``expert``) or ``random`` as a policy object."""
    if name in ("pibt", "expert"):
        return PIBTPolicy(num_agents)
    if name == "random":
        return RandomPolicy(num_agents)
    raise ValueError(f"unknown baseline policy {name!r} (one of {', '.join(BASELINES)})")
