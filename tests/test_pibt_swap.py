"""PIBT with swap (experts/pibt_swap.py): pinned to the recursive numpy reference of lacam3's
``funcPIBT`` (experts/reference/lacam.py, with this module's two rules: idle agents, partners bound
for the same cell) on random MAPD and lifelong states, conflict-free, the plain PIBT's plan where
nothing needs a swap, and the corridor where plain PIBT waits forever.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env.environment import Environment, Instance
from env.map_specs import load_map
from env.maps import make_map
from env.rollout import make_evaluation
from env.types import EnvConfig
from experts import pibt, pibt_swap, swap
from experts.batching import stack_params
from experts.policies import PIBTPolicy, PIBTSwapPolicy
from experts.registry import make_policy, make_teacher
from experts.reference.lacam import _SwapPIBT
from test_pibt import _hypothesis_envs, assert_conflict_free, planner_params, random_state


class _GoalFreeSwapPIBT(_SwapPIBT):
    """The reference with this module's two rules: an agent without a goal (MAPD's idle agents)
    has distance 0 everywhere (no swap is ever required for it) and holds no goal cell; a partner
    heading for i's own goal cell is no partner."""

    def _d(self, i, v):
        return 0 if self.goals[i] < 0 else super()._d(i, v)

    def _goal_cell(self, a):
        return None if self.goals[a] < 0 else super()._goal_cell(a)

    def _may_partner(self, i: int, j: int) -> bool:
        return self._goal_cell(j) != self._goal_cell(i)


@functools.lru_cache(maxsize=None)
def _batched():
    def both(params, state, expert):
        _, ok = pibt_swap.next_cells(params, state, expert)
        actions, _ = pibt_swap.plan(params, state, expert)
        plain, _ = pibt.plan(params, state, expert)
        partners = swap.swap_partners(*_partner_inputs(params, state, expert))
        return actions, ok, plain, jnp.any(jnp.stack(partners) != pibt.NIL)

    return jax.jit(jax.vmap(both))


def _partner_inputs(params, state, expert):
    prob, keys, cand, here, occupant, _, _ = pibt_swap._inputs(params, state, expert)
    return prob, here, keys, cand, occupant


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([2, 6, 17]))
def test_matches_reference_on_random_states(seed, n):
    rng = np.random.default_rng(seed)
    envs = _hypothesis_envs()  # room, corridors, warehouse_tiny x (mapd, lmapf), one padded shape
    states = [random_state(env, rng, n, task) for env, task in envs]
    experts = [pibt.init(jax.random.key(int(rng.integers(2**31))), n) for _ in envs]
    params = stack_params([planner_params(env.params) for env, _ in envs])
    batch = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    actions, ok, plain, any_partner = jax.device_get(_batched()(params, batch(states), batch(experts)))
    for k, (env, task) in enumerate(envs):
        state, expert = jax.device_get(states[k]), jax.device_get(experts[k])
        ref = _GoalFreeSwapPIBT.from_params(env.params).plan(state, expert)
        msg = f"setting {k} ({env.grid_map.name}, {task}), seed {seed}, n {n}"
        assert ok[k], msg  # the search's plan is conflict-free: no fallback
        np.testing.assert_array_equal(actions[k], ref, err_msg=msg)
        assert_conflict_free(np.asarray(env.params.obstacles), np.asarray(state.positions), actions[k])
        if not any_partner[k]:  # no agent needs a swap: exactly plain PIBT
            np.testing.assert_array_equal(actions[k], plain[k], err_msg=msg)


def _corridor_env(task: str = "mapf") -> Environment:
    """A one-cell corridor 1 x 7 with one side pocket above its middle: A at its left end
    heading for the right end and B the other way; they can pass only by one stepping into
    the pocket."""
    obstacles = np.ones((2, 7), bool)
    obstacles[1, :] = False
    obstacles[0, 3] = False
    grid = make_map(obstacles, name="pocket")
    inst = Instance(starts=np.asarray([(1, 0), (1, 6)]), goals=[np.asarray([(1, 6)]), np.asarray([(1, 0)])])
    return Environment(grid, EnvConfig(num_agents=2, task=task, max_steps=40), instance=inst)


def test_agents_pass_in_a_corridor_where_plain_pibt_waits_forever():
    env = _corridor_env()
    keys = jax.random.split(jax.random.key(0), 1)
    plain = jax.device_get(make_evaluation(env, PIBTPolicy(2))(None, env.params, None, keys)[0])
    swap = jax.device_get(make_evaluation(env, PIBTSwapPolicy(2))(None, env.params, None, keys)[0])
    assert float(plain["success"][0]) == 0.0  # they meet face to face and neither backs off
    assert float(swap["success"][0]) == 1.0
    assert float(swap["collisions"][0]) == 0.0
    # Each walks 6 cells; one detours through the pocket and both wait a little: a short plan.
    assert float(swap["makespan"][0]) <= 14


def test_dense_mapd_never_collides():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=12, task="mapd", max_steps=200))
    keys = jax.random.split(jax.random.key(1), 2)
    swap = jax.device_get(make_evaluation(env, PIBTSwapPolicy(12))(None, env.params, None, keys)[0])
    assert np.all(np.asarray(swap["collisions"]) == 0)
    assert float(np.mean(swap["throughput"])) > 0


@pytest.mark.slow
def test_mapd_on_warehouse_small_does_not_gridlock_where_plain_pibt_does():
    # 32 agents, 1,200 steps: plain PIBT freezes at the border stations from about step 800 on.
    env = Environment(load_map("warehouse_small"), EnvConfig(num_agents=32, task="mapd", max_steps=1200))
    keys = jax.random.split(jax.random.key(0), 1)
    swap = jax.device_get(make_evaluation(env, PIBTSwapPolicy(32))(None, env.params, None, keys)[0])
    plain = jax.device_get(make_evaluation(env, PIBTPolicy(32))(None, env.params, None, keys)[0])
    assert float(swap["collisions"][0]) == 0
    assert float(swap["throughput"][0]) > 3 * float(plain["throughput"][0])


def test_registry_name_and_distance_tables_required():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=2, task="mapd"))
    assert isinstance(make_policy("pibt_swap", env), PIBTSwapPolicy)
    state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match="distance tables"):
        pibt_swap.plan(env.params.replace(distances=None), state, pibt.init(jax.random.key(0), 2))


def test_separ_driven_by_its_pibt_swap_labels_replays_pibt_swaps_episode():
    # loss.expert = pibt_swap: the policy's BC labels are PIBT with swap's actions on the visited
    # states (the expert-driven stream moves by them), end to end the same episode.
    from env.observation import make_observation_tables
    from separ_jax.model.api import SeparModel
    from separ_jax.model.config import make_config
    from separ_jax.policy import Labelled, SeparPolicy

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=6, max_steps=24))
    model = SeparModel(make_config("tiny", fov=5))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    emit = lambda s: s.state.positions
    ref_metrics, _, ref_positions = make_evaluation(env, PIBTSwapPolicy(6), emit=emit)(None, env.params, None, keys)
    driven = Labelled(SeparPolicy(model, 6, 5, mode="expert"), make_teacher("pibt_swap", env))
    params = model.init(jax.random.PRNGKey(0), 6)
    metrics, _, positions = make_evaluation(env, driven, emit=emit)(params, env.params, make_observation_tables(env), keys)
    np.testing.assert_array_equal(ref_positions, positions)
