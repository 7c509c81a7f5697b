"""The familiar interface over the pure API: ``(obs, state)`` and ``(obs, state, reward, done,
info)`` (SPEC §3.7), with optional auto-reset.

``env.reset`` / ``env.step`` never compute an observation, so rollouts that need none (the
expert, dynamics benchmarks) never pay for it; this wrapper adds
:func:`env.observation.observe` for code that wants gym-style tuples::

    wrapped = ObservationWrapper(Environment(grid_map, config), fov=11)
    obs, state = wrapped.reset(key)                        # obs [N, NUM_CHANNELS, 11, 11]
    obs, state, reward, done, info = wrapped.step(key, state, actions)

Both are pure and jittable, and vmap over keys/states. With ``auto_reset=True`` a step that
ends the episode returns the first observation and state of a fresh episode (drawn from the
step's key); ``info`` and ``reward`` still describe the step that ended, and the final state
of the ended episode is in ``info.final_state`` so learners can bootstrap through truncation.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from env.environment import Environment
from env.observation import DEFAULT_FOV, ObservationTables, make_observation_tables, observe
from env.types import EnvParams, EnvState, StepInfo


@struct.dataclass
class WrappedInfo:
    """:class:`env.types.StepInfo` plus the state the step produced before any auto-reset."""

    step: StepInfo
    final_state: EnvState


class ObservationWrapper:
    """``reset -> (obs, state)``, ``step -> (obs, state, reward, done, info)`` over an env."""

    def __init__(self, env: Environment, fov: int = DEFAULT_FOV, auto_reset: bool = False, dtype=jnp.bfloat16):
        self.env = env
        self.fov = fov
        self.auto_reset = auto_reset
        self.dtype = dtype
        self.tables = make_observation_tables(env)

    def observe(self, state: EnvState, params: Optional[EnvParams] = None,
                tables: Optional[ObservationTables] = None) -> jax.Array:
        """``[N, NUM_CHANNELS, m, m]`` observation of ``state`` (:func:`env.observation.observe`, the same
        function training and evaluation use). ``params``/``tables`` default to this map's;
        pass them to a jitted caller as arguments to keep them out of its program."""
        params = self.env.params if params is None else params
        tables = self.tables if tables is None else tables
        return observe(params, state, tables, self.fov, self.dtype)

    def reset(self, key: jax.Array, params: Optional[EnvParams] = None,
              tables: Optional[ObservationTables] = None) -> tuple[jax.Array, EnvState]:
        """``(obs [N, NUM_CHANNELS, m, m], state)`` of a fresh episode."""
        state = self.env.reset(key, params)
        return self.observe(state, params, tables), state

    def step(self, key: jax.Array, state: EnvState, actions: jax.Array, params: Optional[EnvParams] = None,
             tables: Optional[ObservationTables] = None):
        """``(obs, state, reward [N], done [], info WrappedInfo)``; see the module docstring."""
        k_step, k_reset = jax.random.split(key)
        nxt, reward, done, info = self.env.step(k_step, state, actions, params)
        out = nxt
        if self.auto_reset:
            fresh = self.env.reset(k_reset, params)
            out = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, nxt)
        return self.observe(out, params, tables), out, reward, done, WrappedInfo(step=info, final_state=nxt)
