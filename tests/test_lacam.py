"""LaCAM (experts/lacam.py): pinned to the numpy reference (same plans, node and iteration
counts, every variant), plans valid under SPEC §3.4, complete on tiny solvable instances, no
plan where none exists, the queue-free constraint tree equal to LaCAM's queue, batching,
compile-once, the host time budget, and the policy in the env.

Compilation dominates the cost: instances share padded maps and a few agent counts, and each
setting runs as one vmapped program.
"""

from __future__ import annotations

import dataclasses
import functools
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env.environment import Environment, Instance
from env.maps import make_map, parse_pogema_string
from env.rollout import make_rollout, reset_episodes
from env.types import EnvConfig
from experts import lacam, pibt
from experts.batching import pad_map, stack_params
from experts.policies import LaCAMPolicy
from lacam_reference import NO_SOLUTION, SOLVED, ReferenceLaCAM, check_plan

# One-cell corridors, dead ends and a loop: PIBT alone livelocks here.
from test_pibt import CORRIDORS  # noqa: E402  (the same map as the PIBT tests)

ROOM = """
.......
.#.#.#.
.......
.#.#.#.
.......
"""

H, W = 7, 11  # the padded shape every test map shares


def _maps():
    return [pad_map(parse_pogema_string(CORRIDORS, name="corridors"), H, W),
            pad_map(parse_pogema_string(ROOM, name="room"), H, W)]


def _instances(rng: np.random.Generator, n: int, count: int):
    """``count`` random one-shot instances with N agents on the test maps: ``(envs, params, states)``."""
    envs = []
    maps = _maps()
    for k in range(count):
        grid = maps[k % len(maps)]
        free = np.argwhere(grid.free)
        idx = rng.choice(len(free), 2 * n, replace=False)
        inst = Instance(starts=free[idx[:n]], goals=[free[idx[n + i]][None] for i in range(n)])
        envs.append(Environment(grid, EnvConfig(num_agents=n, task="mapf", max_steps=64), instance=inst))
    params = stack_params([e.params for e in envs])
    states = jax.vmap(envs[0].reset)(jax.random.split(jax.random.key(0), count), params)
    return envs, params, states


@functools.lru_cache(maxsize=None)
def _batched(config: lacam.LaCAMConfig):
    return jax.jit(jax.vmap(lambda p, s, g: lacam.solve(p, s, g, config)))


def _row(tree, k):
    return jax.tree.map(lambda x: np.asarray(x[k]), tree)


def _assert_equal_to_reference(envs, params, states, config: lacam.LaCAMConfig):
    out = jax.device_get(_batched(config)(params, states.positions, states.goals))
    for k, env in enumerate(envs):
        ref = ReferenceLaCAM.from_params(env.params, max_nodes=config.max_nodes, max_iterations=config.max_iterations,
                                         reinsert=config.reinsert, swap=config.swap, rewire=config.rewire,
                                         horizon=config.horizon).solve(states.positions[k], states.goals[k])
        status = int(out.status[k])
        got = (lacam.SOLVED if status == lacam.TOO_LONG else status, int(out.nodes[k]), int(out.iterations[k]))
        assert got == (ref["status"], ref["nodes"], ref["iterations"]), (k, config)
        if ref["status"] == SOLVED:
            assert int(out.length[k]) == ref["length"]
            if status == lacam.SOLVED:
                np.testing.assert_array_equal(out.paths[k][: ref["length"] + 1], np.asarray(ref["paths"]))
    return out


# ---------------------------------------------------------------------- reference equality
VARIANTS = [
    lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64),  # the default rules
    lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64, swap=False, rewire=False),  # plain LaCAM
    lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64, reinsert=True, swap=False),  # LaCAM* reinsertion
    lacam.LaCAMConfig(max_nodes=300, max_iterations=1200, max_length=64, horizon=24),  # pruning, small node cap
]


@pytest.mark.parametrize("config", VARIANTS, ids=["default", "plain", "reinsert", "horizon"])
def test_matches_reference_on_small_instances(config):
    rng = np.random.default_rng(7)
    envs, params, states = _instances(rng, 7, 12)
    out = _assert_equal_to_reference(envs, params, states, config)
    # The set exercises more than the easy path: some searches take many iterations.
    assert int(np.max(out.iterations)) > int(np.max(out.length)) + 1


@settings(max_examples=6, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_matches_reference_hypothesis(seed):
    envs, params, states = _instances(np.random.default_rng(seed), 5, 4)
    _assert_equal_to_reference(envs, params, states, VARIANTS[0])


# ---------------------------------------------------------------------- plans and completeness
OPEN = make_map(np.zeros((4, 4), bool), name="open4")  # biconnected, not a cycle: every instance
# with >= 2 free cells is solvable (Kornhauser et al. 1984)
BIG = lacam.LaCAMConfig(max_nodes=20000, max_iterations=20000, max_length=96)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([3, 9]))
def test_plans_are_valid_and_tiny_solvable_instances_are_solved(seed, n):
    rng = np.random.default_rng(seed)
    free = np.argwhere(OPEN.free)
    envs = []
    for _ in range(3):
        starts, goals = free[rng.choice(len(free), n, replace=False)], free[rng.choice(len(free), n, replace=False)]
        envs.append(Environment(OPEN, EnvConfig(num_agents=n, task="mapf", max_steps=96),
                                instance=Instance(starts=starts, goals=[g[None] for g in goals])))
    params = stack_params([e.params for e in envs])
    states = jax.vmap(envs[0].reset)(jax.random.split(jax.random.key(0), 3), params)
    out = jax.device_get(_batched(BIG)(params, states.positions, states.goals))
    for k, env in enumerate(envs):
        assert int(out.status[k]) == lacam.SOLVED, (seed, n, k, lacam.STATUS_NAMES[int(out.status[k])])
        goals = np.asarray(env.params.goal_cells)[np.asarray(states.goals[k])]
        check_plan(OPEN.obstacles, out.paths[k][: int(out.length[k]) + 1], np.asarray(states.positions[k]), goals)
        # After the makespan the plan stays on the goals.
        assert (out.paths[k][int(out.length[k]):] == goals[None]).all()


def test_plans_on_corridors_are_valid():
    envs, params, states = _instances(np.random.default_rng(3), 7, 12)
    out = jax.device_get(_batched(VARIANTS[0])(params, states.positions, states.goals))
    assert (out.status == lacam.SOLVED).sum() >= 6
    for k, env in enumerate(envs):
        if int(out.status[k]) == lacam.SOLVED:
            goals = np.asarray(env.params.goal_cells)[np.asarray(states.goals[k])]
            check_plan(env.grid_map.obstacles, out.paths[k][: int(out.length[k]) + 1], np.asarray(states.positions[k]), goals)


def _corridor_swap():
    """Two agents in a 1 x 3 corridor that must exchange cells: no solution exists."""
    grid = make_map(np.zeros((1, 3), bool), name="line")
    inst = Instance(starts=np.array([[0, 0], [0, 1]]), goals=[np.array([[0, 1]]), np.array([[0, 0]])])
    return Environment(grid, EnvConfig(num_agents=2, task="mapf", max_steps=16), instance=inst)


def test_no_solution_is_reported_not_planned():
    env = _corridor_swap()
    state = env.reset(jax.random.key(0))
    config = lacam.LaCAMConfig(max_nodes=64, max_iterations=500, max_length=16)
    out = jax.device_get(lacam.solve(env.params, state.positions, state.goals, config))
    assert int(out.status) == lacam.NO_SOLUTION and not bool(out.solved) and int(out.length) == 0
    ref = ReferenceLaCAM.from_params(env.params, max_nodes=64, max_iterations=500).solve(state.positions, state.goals)
    assert (ref["status"], ref["nodes"], ref["iterations"]) == (NO_SOLUTION, int(out.nodes), int(out.iterations))
    assert (out.paths == np.asarray(state.positions)[None]).all()  # no plan: the start, held
    # With a horizon the same exhaustion is not a proof: "not found within the budget".
    pruned = lacam.solve(env.params, state.positions, state.goals, dataclasses.replace(config, horizon=1))
    assert int(pruned.status) == lacam.BUDGET


def test_budget_and_too_long_statuses():
    envs, params, states = _instances(np.random.default_rng(7), 7, 12)
    tight = lacam.LaCAMConfig(max_nodes=600, max_iterations=5, max_length=64)
    out = jax.device_get(_batched(tight)(params, states.positions, states.goals))
    assert set(np.unique(out.status)) <= {lacam.SOLVED, lacam.BUDGET} and (out.status == lacam.BUDGET).any()
    assert (out.iterations <= 5).all()
    short = lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=4)
    out = jax.device_get(_batched(short)(params, states.positions, states.goals))
    too_long = out.status == lacam.TOO_LONG
    assert too_long.any() and not out.solved[too_long].any() and (out.length[too_long] > 4).all()
    for k in np.where(too_long)[0]:  # the first steps of the plan are still conflict-free moves
        check_plan(envs[k].grid_map.obstacles, out.paths[k], np.asarray(states.positions[k]), out.paths[k][-1])


# ---------------------------------------------------------------------- building blocks
def test_candidate_keys_equal_pibt_candidate_keys():
    envs, params, states = _instances(np.random.default_rng(1), 7, 4)
    for k, env in enumerate(envs):
        p = jax.tree.map(lambda x: x[k], params)
        s = jax.tree.map(lambda x: x[k], states).replace(time=jnp.int32(5))
        prob = lacam._instance(p, s.positions, s.goals)
        cells = s.positions[:, 0] * W + s.positions[:, 1]
        keys, cand = lacam.candidate_keys(prob.dist, prob.blocked, cells, prob.goal_ids, 5, W)
        np.testing.assert_array_equal(keys, pibt.candidate_keys(p, s))
        valid = np.asarray(keys) != pibt.INVALID_KEY
        expected = np.asarray(cells)[:, None] + np.array([0, -1, 1, -W, W])[None]
        np.testing.assert_array_equal(np.asarray(cand)[valid], expected[valid])


def _queue_order(branching: list) -> list:
    """LaCAM's breadth-first constraint queue, literally: each entry the digits (c_0, ..., c_{d-1})."""
    out, queue = [], deque([()])
    while queue:
        node = queue.popleft()
        out.append(node)
        if len(node) < len(branching):
            queue.extend(node + (c,) for c in range(branching[len(node)]))
    return out


def test_counter_decoding_equals_lacams_queue():
    # Three agents with 3, 1 and 2 candidates (keys sorted: the digit is the trial position).
    keys = jnp.array([[[0, 1, 2, 63, 63], [0, 63, 63, 63, 63], [0, 1, 63, 63, 63]]], jnp.int32)
    cand = jnp.array([[[10, 11, 12, 0, 0], [20, 0, 0, 0, 0], [30, 31, 0, 0, 0]]], jnp.int32)
    order = jnp.array([[2, 0, 1]], jnp.int32)  # depth 0 constrains agent 2, depth 1 agent 0, depth 2 agent 1
    queue = _queue_order([2, 3, 1])
    for k, digits in enumerate(queue):
        fixed, exhausted = lacam._constraints(keys, cand, order, jnp.array([k], jnp.int32))
        expected = [pibt.NIL] * 3
        for depth, c in enumerate(digits):
            agent = int(order[0, depth])
            expected[agent] = int(cand[0, agent, c])
        assert not bool(exhausted[0]) and fixed[0].tolist() == expected, (k, digits)
    _, exhausted = lacam._constraints(keys, cand, order, jnp.array([len(queue)], jnp.int32))
    assert bool(exhausted[0])


def test_config_hash_is_deterministic_and_spreads():
    cells = jnp.asarray(np.random.default_rng(0).integers(0, 441, (2000, 16)), jnp.int32)
    h = np.asarray(lacam.config_hash(cells))
    assert (h >= 0).all() and np.array_equal(h, np.asarray(lacam.config_hash(cells)))
    assert len(np.unique(h & 1023)) > 800  # the low bits (the slot) use the whole table


def test_fixed_agents_in_pibt_search():
    """pibt._search_loop with ``fixed``: a fixed agent keeps its cell and the others plan around it;
    without ``fixed`` the search is unchanged."""
    env = _instances(np.random.default_rng(2), 5, 1)[0][0]
    state = env.reset(jax.random.key(0))
    expert = pibt.init(jax.random.key(1), 5)
    inputs, w = pibt._search_inputs(env.params, state, expert, "path")
    free_last, _, _ = pibt._search_loop(*inputs, w)
    nil_last, _, _ = pibt._search_loop(*inputs, w, fixed=jnp.full((1, 5), pibt.NIL, jnp.int32))
    np.testing.assert_array_equal(free_last, nil_last)
    # Every agent fixed on its own cell: no search step, every agent stays.
    all_fixed, _, steps = pibt._search_loop(*inputs, w, fixed=inputs[1])
    assert int(steps) == 0
    assert (np.asarray(pibt._actions_of(all_fixed[0], state, "path")) == 0).all()
    # One agent fixed on a neighbouring cell: it moves there, and the joint move stays conflict-free.
    keys = np.asarray(inputs[0][0])
    agent = int(np.argmax((keys[:, 1:] != pibt.INVALID_KEY).any(axis=1)))
    action = 1 + int(np.argmax(keys[agent, 1:] != pibt.INVALID_KEY))
    target = int(inputs[1][0, agent]) + [0, -1, 1, -w, w][action]
    fixed = jnp.full((1, 5), pibt.NIL, jnp.int32).at[0, agent].set(target)
    last, _, _ = pibt._search_loop(*inputs, w, fixed=fixed)
    actions = np.asarray(pibt._actions_of(last[0], state, "path"))
    assert actions[agent] == action
    nxt = np.asarray(state.positions) + np.asarray([[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]])[actions]
    assert len({tuple(c) for c in nxt}) == 5


def test_compiles_once_per_configuration():
    envs, params, states = _instances(np.random.default_rng(5), 5, 2)
    config = lacam.LaCAMConfig(max_nodes=100, max_iterations=100, max_length=32)
    solve = jax.jit(lacam.solve, static_argnums=3)
    for k in range(2):
        p = jax.tree.map(lambda x: x[k], params)
        jax.block_until_ready(solve(p, states.positions[k], states.goals[k], config))
    assert solve._cache_size() == 1


@pytest.mark.slow
def test_vmap_and_nested_vmap_equal_single_solves_and_solve_batch():
    envs, params, states = _instances(np.random.default_rng(11), 5, 4)
    config = lacam.LaCAMConfig(max_nodes=300, max_iterations=300, max_length=48)
    flat = jax.device_get(_batched(config)(params, states.positions, states.goals))
    nested = jax.vmap(jax.vmap(lambda p, s, g: lacam.solve(p, s, g, config)))
    two = jax.tree.map(lambda x: x.reshape(2, 2, *x.shape[1:]), (params, states.positions, states.goals))
    nested_out = jax.device_get(jax.jit(nested)(*two))
    batch = jax.device_get(lacam.solve_batch(params, states.positions, states.goals, config, chunk_iterations=7))
    for k in range(4):
        single = jax.device_get(lacam.solve(jax.tree.map(lambda x: x[k], params), states.positions[k], states.goals[k], config))
        for out in (_row(flat, k), _row(nested_out, (k // 2, k % 2)), _row(batch, k)):
            for field in ("status", "nodes", "iterations", "length", "paths"):
                np.testing.assert_array_equal(getattr(out, field), getattr(single, field), err_msg=field)


def test_host_time_budget_stops_the_search():
    envs, params, states = _instances(np.random.default_rng(7), 7, 12)
    config = lacam.LaCAMConfig(max_nodes=5000, max_iterations=20000, max_length=64, swap=False, rewire=False)
    out = jax.device_get(lacam.solve_batch(params, states.positions, states.goals, config, time_budget_s=0.0,
                                           chunk_iterations=3))
    # One chunk of 3 iterations ran: the harder instances stop with BUDGET, none is wrong.
    assert (out.iterations <= 3).all() and (out.status == lacam.BUDGET).any()
    assert set(np.unique(out.status)) <= {lacam.SOLVED, lacam.BUDGET}


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="max_nodes"):
        lacam.LaCAMConfig(max_nodes=0)
    with pytest.raises(ValueError, match="horizon"):
        lacam.LaCAMConfig(horizon=-1)
    with pytest.raises(ValueError, match="2\\*\\*24|16777216"):
        lacam.LaCAMConfig(max_iterations=2**24)


# ---------------------------------------------------------------------- the policy in the env
@pytest.mark.parametrize("task", ["mapf", "lmapf"])
def test_policy_rollout_is_conflict_free_and_solves_mapf(task):
    grid = pad_map(parse_pogema_string(CORRIDORS, name="corridors"), H, W)
    rng = np.random.default_rng(4)
    free = np.argwhere(grid.free)
    n, steps = 6, 40
    envs = []
    for _ in range(3):
        idx = rng.choice(len(free), 2 * n, replace=False)
        goals = [free[idx[n + i]][None] for i in range(n)] if task == "mapf" else \
            [free[rng.choice(len(free), 4)] for _ in range(n)]
        envs.append(Environment(grid, EnvConfig(num_agents=n, task=task, max_steps=steps, collision="pogema_soft"),
                                instance=Instance(starts=free[idx[:n]], goals=goals)))
    params = stack_params([e.params for e in envs])
    config = lacam.LaCAMConfig(max_nodes=500, max_iterations=500, max_length=steps, horizon=steps if task == "mapf" else 0)
    policy = LaCAMPolicy(n, config, replan_every=0 if task == "mapf" else 8)
    env = envs[0]

    @jax.jit
    def run(params, keys):
        start, key = reset_episodes(env, policy, keys, params, 0)
        rollout = make_rollout(env, policy, steps, emit=lambda s: jnp.sum(s.info.blocked), params_axis=0)
        return rollout(None, params, None, start, key)

    final, blocked = run(params, jax.random.split(jax.random.key(0), 3))
    assert int(jnp.sum(blocked)) == 0  # plans and the PIBT fallback are conflict-free
    metrics = jax.device_get(jax.vmap(env.metrics)(final.env, params))
    if task == "mapf":
        assert np.asarray(metrics["success"]).all()
    else:
        assert np.asarray(metrics["goals_reached"]).sum() > 0
