"""LaCAM (experts/lacam.py): pinned to the numpy reference (same plans, node and iteration
counts, every variant), plans valid under SPEC §3.4, complete on tiny solvable instances, no
plan where none exists, the queue-free constraint tree equal to LaCAM's queue, batching,
compile-once, the host time budget, and the policy in the env.

Compilation dominates the cost, so the default suite compiles the search twice: every batched
search runs on one shape (N = 7 agents, B = 12 instances, maps padded to 7 x 11) under two
configurations, ``DEFAULT`` (the default rules; ``jax.vmap(lacam.solve)``) and ``PRUNED``
(horizon with the g + h bound, frequent restarts, small node and iteration budgets, a plan
buffer shorter than the horizon; :func:`lacam.solve_batch`), each solved once per module on the
shared instances (fixtures) and read by several tests. The remaining rule variants (plain
LaCAM, reinsertion, the depth-only horizon, no restarts) and the vmap / nested vmap / single
solve / solve_batch equivalence are ``slow``.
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
from env.padding import pad_map
from env.rollout import make_rollout, reset_episodes
from env.types import EnvConfig
from experts import lacam, pibt
from experts.batching import stack_params
from experts.policies import LaCAMPolicy
from experts.reference.lacam import SOLVED, ReferenceLaCAM, check_plan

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
N, B = 7, 12  # agents and instances of every batched search in the default suite

DEFAULT = lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64)
# Pruning (plans of <= 24 steps), restarts after 3 stalled expansions, a node and an iteration
# budget that some instances exhaust, and plans of 17..24 steps that overflow the 16-step buffer.
PRUNED = lacam.LaCAMConfig(max_nodes=100, max_iterations=150, max_length=16, horizon=24, restart_after=3)
SLOW_VARIANTS = {
    "plain": lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64, swap=False, rewire=False,
                               restart_after=0),
    "reinsert": lacam.LaCAMConfig(max_nodes=600, max_iterations=1200, max_length=64, reinsert=True, swap=False),
    "depth_horizon": lacam.LaCAMConfig(max_nodes=300, max_iterations=1200, max_length=64, horizon=24, bound=False),
    "no_restart": lacam.LaCAMConfig(max_nodes=300, max_iterations=1200, max_length=64, horizon=24, restart_after=0),
}
NO_PLAN, FAR = B - 2, B - 1  # the shared batch's unsolvable instance and its 34-step one


def _maps():
    return [pad_map(parse_pogema_string(CORRIDORS, name="corridors"), H, W),
            pad_map(parse_pogema_string(ROOM, name="room"), H, W)]


def _env(grid, starts, goals) -> Environment:
    return Environment(grid, EnvConfig(num_agents=N, task="mapf", max_steps=64),
                       instance=Instance(starts=np.asarray(starts), goals=[np.asarray(g)[None] for g in goals]))


def _no_solution_env() -> Environment:
    """Two agents in a 1 x 3 corridor that must exchange cells (no plan exists) and five on their
    goals in walled-in cells."""
    obstacles = np.ones((H, W), bool)
    obstacles[0, :3] = False
    walled = [(2, 0), (2, 2), (2, 4), (2, 6), (2, 8)]
    for cell in walled:
        obstacles[cell] = False
    starts = [(0, 0), (0, 1), *walled]
    goals = [(0, 1), (0, 0), *walled]
    return _env(make_map(obstacles, name="swap-line"), starts, goals)


def _far_goal_env() -> Environment:
    """One agent 34 steps from its goal along a winding corridor, six on their goals in walled-in
    cells: the plan's makespan is 34, and its lower bound at the start already says so."""
    obstacles = np.ones((H, W), bool)
    obstacles[2], obstacles[4], obstacles[6] = False, False, False
    obstacles[3, W - 1] = obstacles[5, 0] = False
    walled = [(0, c) for c in range(0, W, 2)]
    for cell in walled:
        obstacles[cell] = False
    return _env(make_map(obstacles, name="snake"), [(2, 0), *walled], [(6, W - 1), *walled])


def _stack(envs):
    params = stack_params([e.params for e in envs])
    states = jax.vmap(envs[0].reset)(jax.random.split(jax.random.key(0), len(envs)), params)
    return envs, params, states


def _instances(rng: np.random.Generator, count: int = B) -> list:
    """``count`` random one-shot instances with N agents on the corridors and room maps."""
    envs = []
    maps = _maps()
    for k in range(count):
        grid = maps[k % len(maps)]
        free = np.argwhere(grid.free)
        idx = rng.choice(len(free), 2 * N, replace=False)
        envs.append(_env(grid, free[idx[:N]], free[idx[N:]]))
    return envs


@functools.lru_cache(maxsize=None)
def _batched(config: lacam.LaCAMConfig):
    return jax.jit(jax.vmap(lambda p, s, g: lacam.solve(p, s, g, config)))


def _solve(config, batch):
    _, params, states = batch
    # The planner never reads the random-start cells; one shape for all maps keeps one program.
    params = params.replace(start_cells=jnp.zeros((params.start_cells.shape[0], 1, 2), jnp.int32))
    return jax.device_get(_batched(config)(params, states.positions, states.goals))


def _row(tree, k):
    return jax.tree.map(lambda x: np.asarray(x[k]), tree)


@pytest.fixture(scope="module")
def batch():
    """10 random instances on the corridors and room maps, one without a plan (``NO_PLAN``) and
    one whose plan needs 34 steps (``FAR``)."""
    return _stack(_instances(np.random.default_rng(7), B - 2) + [_no_solution_env(), _far_goal_env()])


@pytest.fixture(scope="module")
def default_out(batch):
    return _solve(DEFAULT, batch)


@pytest.fixture(scope="module")
def pruned_out(batch):
    """The pruned search through :func:`lacam.solve_batch` (host chunks of 64 iterations: the
    reference equality then also pins chunking; the vmap path is pinned by ``default_out``)."""
    _, params, states = batch
    return jax.device_get(lacam.solve_batch(params, states.positions, states.goals, PRUNED, chunk_iterations=64))


def _reference(env, config: lacam.LaCAMConfig) -> ReferenceLaCAM:
    return ReferenceLaCAM.from_params(env.params, max_nodes=config.max_nodes, max_iterations=config.max_iterations,
                                      reinsert=config.reinsert, swap=config.swap, rewire=config.rewire,
                                      horizon=config.horizon, bound=config.bound, restart_after=config.restart_after)


def _assert_equal_to_reference(batch, out, config: lacam.LaCAMConfig):
    """Status, node and iteration counts, makespan and the plan (its first ``max_length`` steps
    for ``TOO_LONG``) of every instance equal the reference's."""
    envs, _, states = batch
    for k, env in enumerate(envs):
        ref = _reference(env, config).solve(states.positions[k], states.goals[k])
        status = int(out.status[k])
        got = (lacam.SOLVED if status == lacam.TOO_LONG else status, int(out.nodes[k]), int(out.iterations[k]))
        assert got == (ref["status"], ref["nodes"], ref["iterations"]), (k, config)
        if ref["status"] == SOLVED:
            assert int(out.length[k]) == ref["length"]
            shown = min(ref["length"], config.max_length) + 1
            np.testing.assert_array_equal(out.paths[k][:shown], np.asarray(ref["paths"])[:shown])


# ---------------------------------------------------------------------- reference equality
def test_default_rules_match_reference(batch, default_out):
    _assert_equal_to_reference(batch, default_out, DEFAULT)
    # The set exercises more than the easy path: some searches take many iterations.
    assert int(np.max(default_out.iterations)) > int(np.max(default_out.length)) + 1


def test_pruned_search_with_restarts_matches_reference(batch, pruned_out):
    _assert_equal_to_reference(batch, pruned_out, PRUNED)
    status = pruned_out.status
    assert {lacam.SOLVED, lacam.BUDGET, lacam.TOO_LONG} <= set(np.unique(status).tolist())
    # Both budgets bind somewhere: the node cap and the iteration cap.
    budget = status == lacam.BUDGET
    assert (pruned_out.iterations[budget] == PRUNED.max_iterations).any()
    assert (pruned_out.nodes[budget] == PRUNED.max_nodes).any()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW_VARIANTS))
def test_rule_variants_match_reference(batch, name):
    config = SLOW_VARIANTS[name]
    _assert_equal_to_reference(batch, _solve(config, batch), config)


@settings(max_examples=3, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_matches_reference_hypothesis(seed):
    batch = _stack(_instances(np.random.default_rng(seed)))
    _assert_equal_to_reference(batch, _solve(DEFAULT, batch), DEFAULT)


# ---------------------------------------------------------------------- plans and completeness
TINY = pad_map(make_map(np.zeros((3, 3), bool), name="open3"), H, W)  # biconnected, not a cycle:
# with >= 2 free cells every instance is solvable (Kornhauser et al. 1984); 7 agents leave 2


@settings(max_examples=3, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1))
def test_plans_are_valid_and_tiny_solvable_instances_are_solved(seed):
    rng = np.random.default_rng(seed)
    free = np.argwhere(TINY.free)
    envs, params, states = _stack([_env(TINY, free[rng.choice(len(free), N, replace=False)],
                                        free[rng.choice(len(free), N, replace=False)]) for _ in range(B)])
    out = _solve(DEFAULT, (envs, params, states))
    for k, env in enumerate(envs):
        assert int(out.status[k]) == lacam.SOLVED, (seed, k, lacam.STATUS_NAMES[int(out.status[k])])
        goals = np.asarray(env.params.goal_cells)[np.asarray(states.goals[k])]
        check_plan(TINY.obstacles, out.paths[k][: int(out.length[k]) + 1], np.asarray(states.positions[k]), goals)
        # After the makespan the plan stays on the goals.
        assert (out.paths[k][int(out.length[k]):] == goals[None]).all()


def test_plans_on_corridors_are_valid(batch, default_out, pruned_out):
    envs, _, states = batch
    assert (default_out.status == lacam.SOLVED).sum() >= 8
    for out in (default_out, pruned_out):
        for k in np.where(out.status == lacam.SOLVED)[0]:
            goals = np.asarray(envs[k].params.goal_cells)[np.asarray(states.goals[k])]
            check_plan(envs[k].grid_map.obstacles, out.paths[k][: int(out.length[k]) + 1],
                       np.asarray(states.positions[k]), goals)
    assert (pruned_out.length[pruned_out.status == lacam.SOLVED] <= PRUNED.horizon).all()


def test_no_solution_is_reported_not_planned(batch, default_out, pruned_out):
    out = _row(default_out, NO_PLAN)
    assert int(out.status) == lacam.NO_SOLUTION and not bool(out.solved) and int(out.length) == 0
    start = np.asarray(batch[2].positions[NO_PLAN])
    assert (out.paths == start[None]).all()  # no plan: the start, held
    # Restarts revisit the exhausted start, so the pruned search's small budget ends first.
    assert int(pruned_out.status[NO_PLAN]) == lacam.BUDGET and int(pruned_out.nodes[NO_PLAN]) == 3
    # The bound: 34 steps are needed, the horizon is 24, so the start is cut at once, and an
    # exhaustion after a cut is "not found within the horizon" (BUDGET), never NO_SOLUTION.
    assert int(default_out.status[FAR]) == lacam.SOLVED and int(default_out.length[FAR]) == 34
    assert int(pruned_out.status[FAR]) == lacam.BUDGET and int(pruned_out.iterations[FAR]) == 1


def test_budget_and_too_long_statuses(batch, pruned_out):
    envs, _, states = batch
    assert (pruned_out.iterations <= PRUNED.max_iterations).all() and (pruned_out.nodes <= PRUNED.max_nodes).all()
    too_long = pruned_out.status == lacam.TOO_LONG
    assert too_long.any() and not pruned_out.solved[too_long].any()
    assert (pruned_out.length[too_long] > PRUNED.max_length).all()
    assert (pruned_out.length[too_long] <= PRUNED.horizon).all()
    for k in np.where(too_long)[0]:  # the first steps of the plan are still conflict-free moves
        check_plan(envs[k].grid_map.obstacles, pruned_out.paths[k], np.asarray(states.positions[k]),
                   pruned_out.paths[k][-1])


def test_restarts_and_the_bound_help_on_the_shared_batch(batch, pruned_out):
    """Within the pruned search's budgets the reference without restarts, and the one with the
    depth-only horizon, each plan fewer of the shared instances (both are on by default for this
    reason; the POGEMA mazes measure it at scale, benchmarks/RESULTS.md)."""
    envs, _, states = batch
    planned = int(((pruned_out.status == lacam.SOLVED) | (pruned_out.status == lacam.TOO_LONG)).sum())
    for variant in (dataclasses.replace(PRUNED, restart_after=0), dataclasses.replace(PRUNED, bound=False)):
        out = [_reference(env, variant).solve(states.positions[k], states.goals[k]) for k, env in enumerate(envs)]
        assert sum(r["status"] == SOLVED for r in out) < planned, variant


# ---------------------------------------------------------------------- building blocks
def test_candidate_keys_equal_pibt_candidate_keys(batch):
    envs, params, states = batch

    @jax.jit
    def both(p, s):
        s = s.replace(time=jnp.int32(5))
        prob = lacam._instance(p, s.positions, s.goals)
        cells = s.positions[:, 0] * W + s.positions[:, 1]
        keys, cand = lacam.candidate_keys(prob.dist, prob.blocked, cells, prob.goal_ids, 5, W)
        return keys, cand, pibt.candidate_keys(p, s), cells

    for k in range(4):
        keys, cand, expected_keys, cells = jax.device_get(both(*jax.tree.map(lambda x: x[k], (params, states))))
        np.testing.assert_array_equal(keys, expected_keys)
        valid = keys != pibt.INVALID_KEY
        expected = cells[:, None] + np.array([0, -1, 1, -W, W])[None]
        np.testing.assert_array_equal(cand[valid], expected[valid])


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
    decode = jax.jit(jax.vmap(lambda k: lacam._constraints(keys, cand, order, k[None])))
    fixed, exhausted = jax.device_get(decode(jnp.arange(len(queue) + 1, dtype=jnp.int32)))
    for k, digits in enumerate(queue):
        expected = [pibt.NIL] * 3
        for depth, c in enumerate(digits):
            agent = int(order[0, depth])
            expected[agent] = int(cand[0, agent, c])
        assert not bool(exhausted[k, 0]) and fixed[k, 0].tolist() == expected, (k, digits)
    assert bool(exhausted[len(queue), 0])


def test_config_hash_is_deterministic_and_spreads():
    cells = jnp.asarray(np.random.default_rng(0).integers(0, 441, (2000, 16)), jnp.int32)
    h = np.asarray(lacam.config_hash(cells))
    assert (h >= 0).all() and np.array_equal(h, np.asarray(lacam.config_hash(cells)))
    assert len(np.unique(h & 1023)) > 800  # the low bits (the slot) use the whole table


def test_fixed_agents_in_pibt_search(batch):
    """pibt._search_loop with ``fixed``: a fixed agent keeps its cell and the others plan around it;
    with no agent fixed the search is the same as without ``fixed``."""
    env = batch[0][2]
    state = env.reset(jax.random.key(0))
    expert = pibt.init(jax.random.key(1), N)
    inputs, w = pibt._search_inputs(env.params, state, expert, "path")
    free_search = jax.jit(lambda: pibt._search_loop(*inputs, w)[0])
    fixed_search = jax.jit(lambda fixed: pibt._search_loop(*inputs, w, fixed=fixed))
    actions_of = jax.jit(lambda last: pibt._actions_of(last[0], state, "path"))
    nil_last, _, _ = fixed_search(jnp.full((1, N), pibt.NIL, jnp.int32))
    np.testing.assert_array_equal(free_search(), nil_last)
    # Every agent fixed on its own cell: no search step, every agent stays.
    all_fixed, _, steps = fixed_search(inputs[1])
    assert int(steps) == 0
    assert (np.asarray(actions_of(all_fixed)) == 0).all()
    # One agent fixed on a neighbouring cell: it moves there, and the joint move stays conflict-free.
    keys = np.asarray(inputs[0][0])
    agent = int(np.argmax((keys[:, 1:] != pibt.INVALID_KEY).any(axis=1)))
    action = 1 + int(np.argmax(keys[agent, 1:] != pibt.INVALID_KEY))
    target = int(inputs[1][0, agent]) + [0, -1, 1, -w, w][action]
    last, _, _ = fixed_search(jnp.full((1, N), pibt.NIL, jnp.int32).at[0, agent].set(target))
    actions = np.asarray(actions_of(last))
    assert actions[agent] == action
    nxt = np.asarray(state.positions) + np.asarray([[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]])[actions]
    assert len({tuple(c) for c in nxt}) == N


def test_compiles_once_per_configuration(batch, default_out):
    """Other maps, starts and goals of the same shapes reuse the compiled search."""
    other = _stack(_instances(np.random.default_rng(5)))
    _solve(DEFAULT, other)
    assert _batched(DEFAULT)._cache_size() == 1


def test_host_time_budget_stops_the_search(batch, pruned_out):
    _, params, states = batch
    out = jax.device_get(lacam.solve_batch(params, states.positions, states.goals, PRUNED, time_budget_s=0.0,
                                           chunk_iterations=3))
    # One chunk of 3 iterations ran: the harder instances stop with BUDGET, none is wrong.
    assert (out.iterations <= 3).all() and (out.status == lacam.BUDGET).any()
    assert set(np.unique(out.status)) <= {lacam.SOLVED, lacam.BUDGET}


@pytest.mark.slow
def test_vmap_nested_vmap_and_solve_batch_equal_single_solves(batch, default_out):
    _, params, states = batch
    chunked = jax.device_get(lacam.solve_batch(params, states.positions, states.goals, DEFAULT, chunk_iterations=7))
    nested = jax.vmap(jax.vmap(lambda p, s, g: lacam.solve(p, s, g, DEFAULT)))
    two = jax.tree.map(lambda x: x.reshape(3, 4, *x.shape[1:]), (params, states.positions, states.goals))
    nested_out = jax.device_get(jax.jit(nested)(*two))
    single = jax.jit(lacam.solve, static_argnums=3)
    for k in range(B):
        alone = jax.device_get(single(jax.tree.map(lambda x: x[k], params), states.positions[k], states.goals[k],
                                      DEFAULT))
        for out in (_row(default_out, k), _row(nested_out, (k // 4, k % 4)), _row(chunked, k)):
            for field in ("status", "nodes", "iterations", "length", "paths"):
                np.testing.assert_array_equal(getattr(out, field), getattr(alone, field), err_msg=field)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="max_nodes"):
        lacam.LaCAMConfig(max_nodes=0)
    with pytest.raises(ValueError, match="horizon"):
        lacam.LaCAMConfig(horizon=-1)
    with pytest.raises(ValueError, match="restart_after"):
        lacam.LaCAMConfig(restart_after=-1)
    with pytest.raises(ValueError, match="2\\*\\*24|16777216"):
        lacam.LaCAMConfig(max_iterations=2**24)


# ---------------------------------------------------------------------- the policy in the env
def test_policy_executes_plans_in_the_env(batch, default_out):
    """mapf: the shared batch's plans (``with_plans``, as the benchmark does) executed in the env:
    no collision, every planned instance ends on its goals, the unsolvable one falls back to PIBT."""
    envs, params, _ = batch
    env, steps = envs[0], 64
    policy = LaCAMPolicy(N, DEFAULT, planning=False)

    @jax.jit
    def run(params, keys, result):
        start, key = reset_episodes(env, policy, keys, params, 0)
        start = start.replace(policy=policy.with_plans(start.policy, result, start.env.time))
        rollout = make_rollout(env, policy, steps, emit=lambda s: jnp.sum(s.info.blocked), params_axis=0)
        return rollout(None, params, None, start, key)

    final, blocked = run(params, jax.random.split(jax.random.key(0), B), default_out)
    assert int(jnp.sum(blocked)) == 0  # plans and the PIBT fallback are conflict-free
    success = np.asarray(jax.device_get(jax.vmap(env.metrics)(final.env, params))["success"])
    np.testing.assert_array_equal(success, default_out.status == lacam.SOLVED)


def test_policy_replans_lifelong_inside_the_rollout():
    grid = pad_map(parse_pogema_string(CORRIDORS, name="corridors"), H, W)
    rng = np.random.default_rng(4)
    free = np.argwhere(grid.free)
    n, steps = 6, 40
    envs = []
    for _ in range(2):
        idx = rng.choice(len(free), n, replace=False)
        goals = [free[rng.choice(len(free), 4)] for _ in range(n)]
        envs.append(Environment(grid, EnvConfig(num_agents=n, task="lmapf", max_steps=steps, collision="pogema_soft"),
                                instance=Instance(starts=free[idx], goals=goals)))
    params = stack_params([e.params for e in envs])
    config = lacam.LaCAMConfig(max_nodes=500, max_iterations=500, max_length=steps)
    policy = LaCAMPolicy(n, config, replan_every=8)
    env = envs[0]

    @jax.jit
    def run(params, keys):
        start, key = reset_episodes(env, policy, keys, params, 0)
        rollout = make_rollout(env, policy, steps, emit=lambda s: (jnp.sum(s.info.blocked), s.extras["lacam_status"]),
                               params_axis=0)
        return rollout(None, params, None, start, key)

    final, (blocked, status) = run(params, jax.random.split(jax.random.key(0), 2))
    assert int(jnp.sum(blocked)) == 0  # plans and the PIBT fallback are conflict-free
    assert (np.asarray(status) == lacam.SOLVED).any()
    metrics = jax.device_get(jax.vmap(env.metrics)(final.env, params))
    assert np.asarray(metrics["goals_reached"]).sum() > 0


# ---------------------------------------------------------------------- LaCAM as the BC teacher
def test_lacam_expert_needs_a_task_with_goals():
    from env.errors import InputError
    from separ_jax.config import resolve_config

    assert resolve_config("smoke", None, ["env.task=mapf", "loss.expert=lacam"]).loss.expert == "lacam"
    assert resolve_config("smoke", None, ["env.task=mapf"]).loss.expert == "pibt"
    with pytest.raises(InputError, match=r"loss.expert = lacam: planner lacam does not support task mapd \(it supports: mapf, lmapf\)"):
        resolve_config("smoke", None, ["env.task=mapd", "loss.expert=lacam"])
    with pytest.raises(InputError, match="loss.expert must be one of pibt, lacam"):
        resolve_config("smoke", None, ["loss.expert=cbs"])


@pytest.mark.slow
def test_lacam_labels_are_lacam_policys_actions_on_the_visited_states():
    """loss.expert = lacam: the labels the behaviour stream stores are those of an independent
    LaCAMPolicy (replanning off the plan) replayed on the same visited states; the first one is
    the first move of a fresh LaCAM plan, and the sampling policy leaves the plans (replans)."""
    from separ_jax.config import resolve_config
    from separ_jax.policy import Labelled
    from separ_jax.train import Trainer

    trainer = Trainer(resolve_config("smoke", None, ["env.task=mapf", "loss.expert=lacam"]))
    assert isinstance(trainer.behaviour, Labelled) and isinstance(trainer.behaviour.teacher, LaCAMPolicy)
    assert isinstance(trainer.expert_driven.teacher, LaCAMPolicy)
    runner = trainer.init(jax.random.PRNGKey(0))
    env, steps, n = trainer.env, trainer.config.rollout_steps, trainer.config.env.num_agents
    rollout = make_rollout(env, trainer.behaviour, steps, emit=lambda s: (s.state, s.extras["expert_actions"]))
    _, (states, labels) = jax.jit(rollout)(runner.params, env.params, trainer.tables, runner.policy, jax.random.key(1))
    config = trainer.behaviour.teacher.config
    labeller = LaCAMPolicy(n, config, replan_every=trainer.behaviour.teacher.replan_every, replan_off_plan=True)
    act = jax.jit(lambda s, plans: labeller.act(None, env.params, s, None, plans, None)[:2])
    plans = runner.policy.policy.teacher
    for t in range(steps):
        state = jax.tree.map(lambda x: x[t], states)
        expected, plans = act(state, plans)
        np.testing.assert_array_equal(labels[t], expected, err_msg=f"step {t}")
    first = jax.tree.map(lambda x: x[0], states)
    fresh = jax.vmap(lambda p, g: lacam.solve(env.params, p, g, config))(first.positions, first.goals)
    solved = np.asarray(fresh.status) == lacam.SOLVED
    assert solved.any()
    np.testing.assert_array_equal(np.asarray(labels[0])[solved],
                                  np.asarray(jax.vmap(lacam.plan_actions, in_axes=(0, None))(fresh.paths, 0))[solved])
    assert (np.asarray(plans.start) > 0).any()  # replanned after the first step
