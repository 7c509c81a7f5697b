"""Rewards (env/rewards.py): known answers per scheme and mode, and ``Environment.step``'s reward
is exactly the rewards module's composition of the step's events."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env import rewards
from env.environment import Environment
from env.maps import make_map, parse_pogema_string
from env.types import PICKING, EnvConfig

# Four agents: 0 blocked, 1 delivered (final goal), 2 picked up, 3 plain step.
BLOCKED = np.array([True, False, False, False])
FINAL = np.array([False, True, False, False])
PICKED = np.array([False, False, True, False])


def cfg(**kw) -> EnvConfig:
    return EnvConfig(num_agents=4, **kw)


def individual(config, picked=PICKED):
    return rewards.individual_rewards(config, jnp.asarray(BLOCKED), rewards.goal_rewards(config, jnp.asarray(FINAL), picked))


def test_goal_reward_numbers():
    assert (rewards.pickup_reward(cfg(goal_reward="split")), rewards.dropoff_reward(cfg(goal_reward="split"))) == (5.0, 5.0)
    assert (rewards.pickup_reward(cfg(goal_reward="final")), rewards.dropoff_reward(cfg(goal_reward="final"))) == (0.0, 10.0)


def test_goal_rewards_split_and_final():
    f, p = jnp.asarray(FINAL), jnp.asarray(PICKED)
    np.testing.assert_array_equal(rewards.goal_rewards(cfg(goal_reward="split"), f, p), [0.0, 5.0, 5.0, 0.0])
    np.testing.assert_array_equal(rewards.goal_rewards(cfg(goal_reward="final"), f, p), [0.0, 10.0, 0.0, 0.0])
    # mapf / lmapf: no pickups, a goal is worth the drop-off reward.
    np.testing.assert_array_equal(rewards.goal_rewards(cfg(goal_reward="split"), f), [0.0, 5.0, 0.0, 0.0])
    np.testing.assert_array_equal(rewards.goal_rewards(cfg(goal_reward="final"), f), [0.0, 10.0, 0.0, 0.0])


def test_individual_rewards_step_and_collision_penalty():
    r = individual(cfg(goal_reward="split"))
    assert r.dtype == jnp.float32 and r.shape == (4,)
    np.testing.assert_allclose(r, [-2.3, 4.7, 4.7, -0.3], rtol=1e-6)
    np.testing.assert_allclose(individual(cfg(goal_reward="final")), [-2.3, 9.7, -0.3, -0.3], rtol=1e-6)
    # A blocked agent that still ends on a goal pays both: -0.3 - 2 + 5.
    both = rewards.individual_rewards(cfg(), jnp.array([True]), rewards.goal_rewards(cfg(), jnp.array([True])))
    np.testing.assert_allclose(both, [2.7], rtol=1e-6)
    custom = cfg(step_penalty=-1.0, collision_penalty=-4.0)
    np.testing.assert_allclose(individual(custom), [-5.0, 4.0, 4.0, -1.0], rtol=1e-6)


def test_shape_rewards_modes():
    r = jnp.array([-2.3, 4.7, 4.7, -0.3], jnp.float32)  # sum 6.8
    np.testing.assert_array_equal(rewards.shape_rewards(cfg(reward_mode="individual"), r), r)
    np.testing.assert_allclose(rewards.shape_rewards(cfg(reward_mode="global"), r), [1.7] * 4, rtol=1e-6)
    # partial, alpha 0.3: 0.3 R_i + 0.7 (6.8 - R_i)
    np.testing.assert_allclose(
        rewards.shape_rewards(cfg(reward_mode="partial", reward_alpha=0.3), r), [5.68, 2.88, 2.88, 4.88], rtol=1e-5
    )
    np.testing.assert_allclose(rewards.shape_rewards(cfg(reward_mode="partial", reward_alpha=1.0), r), r, rtol=1e-6)
    np.testing.assert_allclose(
        rewards.shape_rewards(cfg(reward_mode="partial", reward_alpha=0.0), r), [9.1, 2.1, 2.1, 7.1], rtol=1e-5
    )


def test_step_rewards_composes():
    config = cfg(reward_mode="partial", reward_alpha=0.25, goal_reward="final")
    want = rewards.shape_rewards(config, individual(config))
    got = rewards.step_rewards(config, jnp.asarray(BLOCKED), jnp.asarray(FINAL), jnp.asarray(PICKED))
    np.testing.assert_array_equal(got, want)
    # global gives every agent the mean, so the team's mean reward is unchanged.
    np.testing.assert_allclose(jnp.mean(rewards.step_rewards(cfg(reward_mode="global"), *map(jnp.asarray, (BLOCKED, FINAL, PICKED)))),
                               jnp.mean(individual(cfg())), rtol=1e-6)


# ---------------------------------------------------------------- Environment.step == composition
ROOM = """
.......
.#.#.#.
.......
.#.#.#.
.......
"""


def _room():
    grid = parse_pogema_string(ROOM, name="room")
    return make_map(grid.obstacles, pickups=[(1, 0), (1, 2), (3, 4), (3, 6)], dropoffs=[(0, 3), (4, 3)], name="room")


@functools.lru_cache(maxsize=None)
def _env(task: str, reward_mode: str, goal_reward: str) -> Environment:
    config = EnvConfig(num_agents=8, max_steps=64, task=task, reward_mode=reward_mode, goal_reward=goal_reward, reward_alpha=0.3)
    return Environment(_room(), config, distances=False)


@functools.lru_cache(maxsize=None)
def _rollout(env: Environment):
    @jax.jit
    def run(key, actions):
        k0, key = jax.random.split(key)
        state = env.reset(k0)

        def body(state, xs):
            k, a = xs
            nxt, reward, _, info = env.step(k, state, a)
            return nxt, (state, reward, info)

        return jax.lax.scan(body, state, (jax.random.split(key, actions.shape[0]), actions))[1]

    return run


def _expected(config: EnvConfig, before, info):
    """The step's reward rebuilt from the pre-step state and the step's info, per task."""
    if config.task == "mapd":
        picked = info.reached_goal & (before.phases == PICKING)
        final = info.delivered
    elif config.task == "lmapf":
        picked, final = None, info.reached_goal
    else:  # mapf pays the first step of an arrival only
        picked, final = None, info.reached_goal & (before.arrival_step == 0)
    return rewards.step_rewards(config, info.blocked, final, picked)


def _check(env: Environment, seed: int, actions: np.ndarray):
    before, reward, info = _rollout(env)(jax.random.key(seed), jnp.asarray(actions, jnp.int32))
    # Jitted like the step: XLA fuses the float ops the same way in both programs, while eager
    # op-by-op evaluation may round differently in the last bit.
    want = jax.jit(jax.vmap(functools.partial(_expected, env.config)))(before, info)
    for t in range(actions.shape[0]):
        np.testing.assert_array_equal(np.asarray(reward[t]), np.asarray(want[t]), err_msg=f"step {t}")
    return info


@pytest.mark.parametrize("task", ["mapd", "lmapf", "mapf"])
@pytest.mark.parametrize("reward_mode,goal_reward", [("individual", "split"), ("global", "final"), ("partial", "split")])
def test_step_reward_is_the_rewards_composition(task, reward_mode, goal_reward):
    env = _env(task, reward_mode, goal_reward)
    actions = np.random.default_rng(0).integers(0, 5, size=(40, env.num_agents))
    info = _check(env, 0, actions)
    # The rollout exercised what it checks: collisions and goals happened.
    assert np.asarray(info.blocked).any() and np.asarray(info.reached_goal).any()


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    actions=st.lists(st.lists(st.integers(0, 4), min_size=8, max_size=8), min_size=12, max_size=12),
)
def test_step_reward_composition_on_drawn_episodes(seed, actions):
    _check(_env("mapd", "partial", "split"), seed, np.array(actions))
