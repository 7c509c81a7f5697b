"""The gym-style wrapper: tuples, observation equality with observe, auto-reset."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from env.environment import Environment
from env.map_specs import load_map
from env.observation import make_observation_tables, observe
from env.types import EnvConfig
from env.wrappers import ObservationWrapper


def test_reset_and_step_tuples_match_the_pure_api():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=4, max_steps=3, task="mapd"))
    wrapped = ObservationWrapper(env, fov=7)
    obs, state = jax.jit(wrapped.reset)(jax.random.key(0))
    tables = make_observation_tables(env)
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(observe(env.params, state, tables, 7)))
    assert obs.shape == (4, 13, 7, 7)
    actions = jnp.zeros((4,), jnp.int32)
    step = jax.jit(wrapped.step)
    obs2, state2, reward, done, info = step(jax.random.key(1), state, actions)
    assert reward.shape == (4,) and not bool(done) and int(state2.time) == 1
    np.testing.assert_array_equal(np.asarray(info.final_state.positions), np.asarray(state2.positions))


def test_auto_reset_starts_a_fresh_episode_and_keeps_the_final_state():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=4, max_steps=2, task="lmapf"))
    wrapped = ObservationWrapper(env, fov=5, auto_reset=True)
    obs, state = wrapped.reset(jax.random.key(0))
    step = jax.jit(wrapped.step)
    actions = jnp.ones((4,), jnp.int32)
    obs, state, _, done, info = step(jax.random.key(1), state, actions)
    assert not bool(done) and int(state.time) == 1
    obs, state, _, done, info = step(jax.random.key(2), state, actions)
    assert bool(done) and bool(info.step.truncated)
    assert int(state.time) == 0 and int(info.final_state.time) == 2  # fresh episode, old one kept
    batched = jax.vmap(wrapped.reset)(jax.random.split(jax.random.key(3), 3))
    assert batched[0].shape == (3, 4, 13, 5, 5)
