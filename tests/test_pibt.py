"""The jittable PIBT expert: pinned to the recursive numpy reference (actions and commit order,
both tie-breaks), conflict-free on every map family, the documented priorities and tie-breaks,
the commit order's properties, batching and compile-once.

Compilation dominates the cost of these tests, so maps are padded to shared shapes and run as
one vmapped program per setting (experts.batching), and agent counts come from a small set.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env.analysis import largest_component_mask
from env.environment import Environment, Instance
from env.map_specs import load_map
from env.maps import load_movingai_map, load_pogema_map, make_map, parse_pogema_string
from env.padding import pad_map
from env.paths import shortest_path_action
from env.rollout import make_evaluation, make_rollout, reset_episodes
from env.types import DOWN, DROPPING, IDLE, LEFT, NOOP, PICKING, RIGHT, UP, EnvConfig, EnvParams
from env.warehouse import PRESETS
from experts import pibt
from experts.batching import stack_params
from experts.policies import PIBTPolicy
from experts.reference.pibt import ReferencePIBT, next_positions, plan_reference, plan_with_order_reference
from experts.registry import make_policy

ROOM = """
.......
.#.#.#.
.......
.#.#.#.
.......
"""

# One-cell corridors with dead ends and a loop: backtracking and inheritance chains.
CORRIDORS = """
.....#.....
.###.#.###.
.#.......#.
.#.##.##.#.
...#...#...
##.#.#.#.##
.....#.....
"""


def room_map():
    grid = parse_pogema_string(ROOM, name="room")
    return make_map(grid.obstacles, pickups=[(1, 0), (1, 2), (3, 4), (3, 6)], dropoffs=[(0, 3), (4, 3)], name="room")


def corridor_map():
    grid = parse_pogema_string(CORRIDORS, name="corridors")
    return make_map(grid.obstacles, pickups=[(0, 0), (2, 2), (4, 5), (6, 10)], dropoffs=[(0, 10), (6, 0)], name="corridors")


def planner_params(params: EnvParams) -> EnvParams:
    """Only what the planner reads (so that params of different tasks stack)."""
    return EnvParams(obstacles=params.obstacles, goal_cells=params.goal_cells, cell_goal=params.cell_goal,
                     start_cells=jnp.zeros((1, 2), jnp.int32), pickup_ids=jnp.zeros((0,), jnp.int32),
                     dropoff_ids=jnp.zeros((0,), jnp.int32), distances=params.distances)


def random_state(env: Environment, rng: np.random.Generator, n: int, task: str):
    """A random (not necessarily reachable) state: distinct free cells, goals, phases, counters."""
    free = np.argwhere(largest_component_mask(env.grid_map.free))
    positions = free[rng.choice(len(free), n, replace=False)].astype(np.int32)
    g = env.params.goal_cells.shape[0]
    goals = rng.integers(0, g, n).astype(np.int32)
    if task == "mapd":
        phases = rng.choice([IDLE, PICKING, DROPPING], n).astype(np.int32)
        goals = np.where(phases == IDLE, -1, goals)
    else:
        phases = np.full(n, DROPPING, np.int32)
    # Mostly small step counts (many ties broken by the tie-break), sometimes beyond the cap.
    steps = np.where(rng.random(n) < 0.1, rng.integers(0, 2**25, n), rng.integers(0, 6, n)).astype(np.int32)
    state = env.reset(jax.random.key(0))
    return state.replace(positions=jnp.asarray(positions), goals=jnp.asarray(goals), phases=jnp.asarray(phases),
                         steps_since_goal=jnp.asarray(steps), time=jnp.int32(rng.integers(0, 1000)))


def assert_conflict_free(obstacles: np.ndarray, positions: np.ndarray, actions: np.ndarray):
    nxt = next_positions(positions, actions)
    h, w = obstacles.shape
    assert ((nxt >= 0) & (nxt < [h, w])).all(), "a move leaves the map"
    assert not obstacles[nxt[:, 0], nxt[:, 1]].any(), "a move into an obstacle"
    assert len({tuple(p) for p in nxt}) == len(nxt), "vertex conflict"
    here = {tuple(p): i for i, p in enumerate(positions)}
    for i, q in enumerate(nxt):
        j = here.get(tuple(q))
        if j is not None and j != i:
            assert tuple(nxt[j]) != tuple(positions[i]), "swap conflict"


def assert_commit_order_property(positions: np.ndarray, actions: np.ndarray, order: np.ndarray):
    """What a decoder running in commit order relies on: taking the agents in ``order``, each
    agent's action moves into no cell an earlier agent claimed as its next cell, never swaps
    with an earlier agent, and an agent whose current cell an earlier agent claimed does not
    stay."""
    n = len(positions)
    assert sorted(order.tolist()) == list(range(n)), "commit order is not a permutation"
    nxt = next_positions(positions, actions)
    claimed: dict = {}  # next cell -> the earlier agent that claimed it
    for i in order.tolist():
        here, there = tuple(positions[i]), tuple(nxt[i])
        assert there not in claimed, f"agent {i} moves into a cell claimed by agent {claimed.get(there)}"
        for j in claimed.values():
            assert not (tuple(positions[j]) == there and tuple(nxt[j]) == here), f"agent {i} swaps with {j}"
        if here in claimed:
            assert actions[i] != NOOP, f"agent {i} stays on a cell claimed by agent {claimed[here]}"
        claimed[there] = i


def _both_plans(tiebreak: str):
    """``(params, state, expert) -> (plan's actions, plan_with_order's actions, commit order)``:
    both entry points in one program, so a test pays one compile for the two."""

    def both(params, state, expert):
        actions, _ = pibt.plan(params, state, expert, tiebreak=tiebreak)
        ordered, commit, _ = pibt.plan_with_order(params, state, expert, tiebreak=tiebreak)
        return actions, ordered, commit

    return both


# ---------------------------------------------------------------------- reference equality
@functools.lru_cache(maxsize=None)
def _hypothesis_envs():
    """Six (map, task) settings padded to one shape, for one vmapped plan per agent count."""
    maps = [room_map(), corridor_map(), load_map("warehouse_tiny")]
    h = max(m.height for m in maps)
    w = max(m.width for m in maps)
    out = []
    for m in maps:
        for task in ("mapd", "lmapf"):
            out.append((Environment(pad_map(m, h, w), EnvConfig(num_agents=1, task=task)), task))
    return out


@functools.lru_cache(maxsize=None)
def _batched_plan(tiebreak: str):
    """Both plans, the shortest-path actions and the first agent in priority order, vmapped."""
    both = _both_plans(tiebreak)

    def planned(params, state, expert):
        top = pibt.priority_order(params, state, expert)[0]
        return (*both(params, state, expert), shortest_path_action(params, state.positions, state.goals), top)

    return jax.jit(jax.vmap(planned))


@pytest.mark.parametrize("tiebreak", pibt.TIEBREAKS)
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([1, 6, 17]))
def test_matches_reference_on_random_states(tiebreak, seed, n):
    rng = np.random.default_rng(seed)
    envs = _hypothesis_envs()
    states = [random_state(env, rng, n, task) for env, task in envs]
    experts = [pibt.init(jax.random.key(int(rng.integers(2**31))), n) for _ in envs]
    params = stack_params([planner_params(env.params) for env, _ in envs])
    batch = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    actions, ordered, commit, sps, tops = jax.device_get(_batched_plan(tiebreak)(params, batch(states), batch(experts)))
    for k, (env, _) in enumerate(envs):
        state, expert = jax.device_get(states[k]), jax.device_get(experts[k])
        ref, ref_order = plan_with_order_reference(env.params, state, expert, tiebreak)
        msg = f"setting {k} ({env.grid_map.name}), tiebreak {tiebreak}"
        np.testing.assert_array_equal(actions[k], ref, err_msg=msg)
        np.testing.assert_array_equal(ordered[k], ref, err_msg=msg)
        np.testing.assert_array_equal(commit[k], ref_order, err_msg=msg)
        positions = np.asarray(state.positions)
        assert_conflict_free(np.asarray(env.params.obstacles), positions, actions[k])
        assert_commit_order_property(positions, actions[k], commit[k])
        if tiebreak == "path":
            # The first agent in priority order meets no reservation: if its shortest-path cell
            # is empty now it takes the observation's shortest-path move.
            top, sp = int(tops[k]), sps[k]
            target = tuple(next_positions(positions, sp)[top])
            if target not in {tuple(p) for p in positions} or sp[top] == NOOP:
                assert actions[k][top] == sp[top], msg


@dataclasses.dataclass(frozen=True)
class OrderedPIBT(PIBTPolicy):
    """PIBT with a chosen tie-break that also hands ``plan_with_order``'s actions and commit order
    to ``emit`` (as extras); its actions are ``plan``'s."""

    tiebreak: str = "path"

    def act(self, params, env_params, env_states, obs, state, keys, params_axis=None):
        both = jax.vmap(_both_plans(self.tiebreak), in_axes=(params_axis, 0, 0))
        actions, ordered, commit = both(env_params, env_states, state)
        return actions, state, {"ordered": ordered, "commit": commit}


@pytest.mark.parametrize("tiebreak", pibt.TIEBREAKS)
@pytest.mark.parametrize("task,n", [("mapd", 14), ("lmapf", 14), ("mapf", 10)])
def test_matches_reference_over_whole_episodes(task, n, tiebreak):
    """At every state of a JAX expert episode the reference chooses the same joint action and
    commit order, so the reference driving the same env (same keys) walks the identical
    trajectory."""
    steps = 40
    grid = corridor_map() if task == "mapf" else load_map("warehouse_tiny")
    cfg = EnvConfig(num_agents=n, max_steps=steps, task=task, order_rate=0.25 if task == "mapd" else 0.0, initial_orders=4)
    env = Environment(grid, cfg)
    policy = OrderedPIBT(n, tiebreak=tiebreak)
    emit = lambda s: dict(state=s.state, expert=s.policy_state, actions=s.actions, blocked=jnp.sum(s.info.blocked),
                          extras=s.extras)

    @jax.jit
    def run(keys):
        start, run_key = reset_episodes(env, policy, keys, env.params)
        return make_rollout(env, policy, steps, emit=emit)(None, env.params, None, start, run_key)

    final, out = jax.device_get(run(jax.random.split(jax.random.key(7), 1)))
    ref = ReferencePIBT.from_params(env.params, tiebreak)
    at = lambda tree, t: jax.tree.map(lambda x: x[t, 0], tree)
    for t in range(steps):
        state = at(out["state"], t)
        actions, order = ref.plan_with_order(state, at(out["expert"], t))
        np.testing.assert_array_equal(actions, out["actions"][t, 0], err_msg=f"step {t}")
        np.testing.assert_array_equal(out["extras"]["ordered"][t, 0], actions, err_msg=f"step {t}")
        np.testing.assert_array_equal(out["extras"]["commit"][t, 0], order, err_msg=f"step {t}")
        assert_commit_order_property(np.asarray(state.positions), actions, order)
    positions, actions = out["state"].positions[:, 0], out["actions"][:, 0]
    np.testing.assert_array_equal(positions[1:], next_positions(positions[:-1], actions[:-1]))  # nothing blocked
    assert out["blocked"].sum() == 0
    assert int(final.env.goals_reached.sum()) > 0  # the expert makes progress
    if task == "mapd":
        assert (out["state"].phases[:, 0] == IDLE).any()  # idle agents occurred (slow order stream)


# ---------------------------------------------------------------------- conflict-free rollouts
def _random_instance(grid_map, rng, n: int, goals_per_agent: int, name: str) -> Instance:
    free = np.argwhere(largest_component_mask(grid_map.free))
    starts = free[rng.choice(len(free), n, replace=False)]
    goals = [free[rng.integers(0, len(free), goals_per_agent)] for _ in range(n)]
    return Instance(starts=starts, goals=goals, name=name)


def _assert_expert_rollouts_conflict_free(envs, steps: int):
    """The expert on every env (one batched evaluation): ``(metrics [B], final phases [B, N])``."""
    params = stack_params([e.params for e in envs])
    keys = jax.random.split(jax.random.key(0), len(envs))
    emit = lambda s: {"blocked": jnp.sum(s.info.blocked, axis=-1), "phases": s.next_state.phases}
    run = make_evaluation(envs[0], make_policy("pibt", envs[0]), steps, params_axis=0, emit=emit)
    metrics, _, trace = jax.device_get(run(None, params, None, keys))
    blocked = trace["blocked"].sum(axis=0)
    for k, env in enumerate(envs):
        assert blocked[k] == 0, f"{env.grid_map.name}: {blocked[k]} blocked moves"
        assert metrics["collisions"][k] == 0
    return metrics, trace["phases"][-1]


def test_mapd_expert_has_no_collisions_on_every_warehouse_preset(rule="stay"):
    """Every preset (its geometry; 32 of its pickups and 2 stations, so the tables stay small),
    with a slow order stream so that idle agents must be pushed out of the way. (``pogema_soft``
    is exercised on the shared maps below; a plan without vertex and swap conflicts, checked on
    random states above, is executed unchanged by both rules.)"""
    n, steps = 24, 48
    rng = np.random.default_rng(1)
    maps = [load_map(name) for name in sorted(PRESETS)]
    h, w = max(m.height for m in maps), max(m.width for m in maps)
    cfg = EnvConfig(num_agents=n, max_steps=steps, task="mapd", collision=rule, order_rate=0.3, initial_orders=8)
    envs = []
    for m in maps:
        pickups = m.pickups[rng.choice(len(m.pickups), 32, replace=False)]
        dropoffs = m.dropoffs[:2]
        small = make_map(m.obstacles, pickups=pickups, dropoffs=dropoffs, name=m.name)
        inst = _random_instance(small, rng, n, 1, m.name)
        envs.append(Environment(pad_map(small, h, w), cfg, instance=Instance(starts=inst.starts, goals=[], name=m.name)))
    metrics, phases = _assert_expert_rollouts_conflict_free(envs, steps)
    assert (metrics["goals_reached"] > 0).all()  # every map makes progress
    assert (phases == IDLE).any()  # idle agents did occur


@pytest.mark.parametrize("rule", ["stay", "pogema_soft"])
def test_lmapf_expert_has_no_collisions_on_shared_pogema_and_movingai_maps(shared_maps, rule):
    n, steps = 32, 48
    rng = np.random.default_rng(2)
    maps = [load_pogema_map(str(shared_maps / family / "maps.yaml"), name) for family, name in
            [("mazes", "validation-mazes-seed-000"), ("random", "validation-random-seed-000"), ("warehouse", "wfi_warehouse")]]
    instances = [_random_instance(m, rng, n, 8, m.name) for m in maps]
    for name in ["empty-32-32", "maze-32-32-2", "random-32-32-10", "room-32-32-4", "warehouse-10-20-10-2-1"]:
        grid = load_movingai_map(str(shared_maps / "movingai" / f"{name}.map"))
        maps.append(grid)
        instances.append(_random_instance(grid, rng, n, 8, name))
    h, w = max(m.height for m in maps), max(m.width for m in maps)
    cfg = EnvConfig(num_agents=n, max_steps=steps, task="lmapf", collision=rule)
    envs = [Environment(pad_map(m, h, w), cfg, instance=inst) for m, inst in zip(maps, instances)]
    metrics, _ = _assert_expert_rollouts_conflict_free(envs, steps)
    assert (metrics["goals_reached"] > 0).all()


# ---------------------------------------------------------------------- documented behaviour
def line_env(n: int, starts, width: int = 6, task: str = "lmapf", goals=None, **kw):
    grid = make_map(np.zeros((1, width), bool), pickups=[(0, width - 1)], dropoffs=[(0, 0)], name="line")
    inst = Instance(starts=np.array(starts), goals=[np.array(g) for g in goals] if goals else [], name="line")
    return Environment(grid, EnvConfig(num_agents=n, max_steps=16, task=task, **kw), instance=inst)


def test_priority_order_classes_steps_and_tiebreak():
    env = Environment(room_map(), EnvConfig(num_agents=5, task="mapd"))
    state = env.reset(jax.random.key(0)).replace(
        phases=jnp.array([IDLE, PICKING, DROPPING, PICKING, DROPPING]),
        goals=jnp.array([-1, 0, 1, 2, 3]),
        steps_since_goal=jnp.array([100, 5, 1, 5, 1]),
    )
    # Agents 2 and 4 tie on (DROPPING, 1 step): the larger tie-break goes first. Same for 1, 3.
    expert = pibt.PIBTState(tiebreak=jnp.array([0, 1, 2, 3, 4]))
    assert pibt.priority_order(env.params, state, expert).tolist() == [4, 2, 3, 1, 0]
    expert = pibt.PIBTState(tiebreak=jnp.array([4, 3, 2, 1, 0]))
    assert pibt.priority_order(env.params, state, expert).tolist() == [2, 4, 1, 3, 0]
    # An agent standing on its goal counts 0 steps.
    on_goal = state.replace(positions=state.positions.at[2].set(env.params.goal_cells[1]))
    assert pibt.priority_order(env.params, on_goal, expert).tolist() == [4, 2, 1, 3, 0]


def test_init_draws_a_permutation():
    tb = np.asarray(pibt.init(jax.random.key(3), 50).tiebreak)
    assert sorted(tb.tolist()) == list(range(50))
    assert pibt.step_cap(1) == 2**29 - 1 and pibt.step_cap(512) == 2**20 - 1


def _open_room_state(t: int):
    # Open 3x3 room, agent in the middle, goal at the top-left corner: UP and LEFT are both one
    # step closer, RIGHT and DOWN one step farther.
    grid = make_map(np.zeros((3, 3), bool), name="open")
    inst = Instance(starts=np.array([[1, 1]]), goals=[np.array([[0, 0]])], name="open")
    env = Environment(grid, EnvConfig(num_agents=1, task="lmapf"), instance=inst)
    return env, env.reset(jax.random.key(0)).replace(time=jnp.int32(t))


def test_candidate_order_distance_then_rotation():
    firsts, farther = [], []
    for t in range(4):
        env, state = _open_room_state(t)
        order, valid = pibt.candidates(env.params, state, tiebreak="rotation")
        assert bool(valid.all())
        order = order[0].tolist()
        assert set(order[:2]) == {LEFT, UP} and order[2] == NOOP and set(order[3:]) == {RIGHT, DOWN}
        firsts.append(order[0])
        farther.append(order[3])
    assert firsts == [LEFT, UP, UP, LEFT]  # rank (a - 1 - t) mod 4 over LEFT 1, RIGHT 2, UP 3, DOWN 4
    assert farther == [RIGHT, RIGHT, DOWN, DOWN]


def test_candidate_order_path_tiebreak_closer_moves_in_action_order():
    # Under "path" the closer moves come in action order (LEFT before UP) whatever the time; the
    # farther class keeps the rotation (the same order as under "rotation").
    for t in range(4):
        env, state = _open_room_state(t)
        order, valid = pibt.candidates(env.params, state)  # the default is "path"
        rotation, _ = pibt.candidates(env.params, state, tiebreak="rotation")
        assert bool(valid.all())
        assert order[0].tolist()[:3] == [LEFT, UP, NOOP]
        assert order[0].tolist()[3:] == rotation[0].tolist()[3:]
        keys = pibt.candidate_keys(env.params, state)
        assert int(keys.max()) < pibt.INVALID_KEY and len(set(keys[0].tolist())) == 5
        actions, _ = pibt.plan(env.params, state, pibt.init(jax.random.key(0), 1))
        assert actions.tolist() == [LEFT]


def test_unobstructed_agent_moves_as_the_observations_shortest_path():
    """A lone agent, at every free cell of three maps (padded to one shape: one compile) with
    random goals: under "path" PIBT's action is exactly ``env.paths.shortest_path_action``; under
    "rotation" it is not always."""
    cells = 96  # every map's free cells, cycled up to one batch size

    @jax.jit
    def actions_and_path(params, states, experts):
        plan = lambda tiebreak: jax.vmap(functools.partial(pibt.plan, tiebreak=tiebreak), in_axes=(None, 0, 0))
        sp = jax.vmap(shortest_path_action, in_axes=(None, 0, 0))(params, states.positions, states.goals)
        return plan("path")(params, states, experts)[0], plan("rotation")(params, states, experts)[0], sp

    rng = np.random.default_rng(4)
    differs = 0
    for env, task in _hypothesis_envs():
        if task != "lmapf":
            continue
        free = np.argwhere(largest_component_mask(env.grid_map.free)).astype(np.int32)
        assert len(free) <= cells
        free = np.resize(free, (cells, 2))
        base = env.reset(jax.random.key(0))
        goals = rng.integers(0, env.params.goal_cells.shape[0], cells).astype(np.int32)
        states = jax.vmap(lambda p, g, t: base.replace(positions=p[None], goals=g[None], time=t))(
            jnp.asarray(free), jnp.asarray(goals), jnp.asarray(rng.integers(0, 100, cells), jnp.int32))
        experts = jax.vmap(pibt.init, in_axes=(0, None))(jax.random.split(jax.random.key(1), cells), 1)
        path, rotation, sp = jax.device_get(actions_and_path(planner_params(env.params), states, experts))
        np.testing.assert_array_equal(path, sp, err_msg=env.grid_map.name)
        differs += int((rotation != sp).sum())
    assert differs > 0


def test_commit_order_known_answers():
    expert = pibt.init(jax.random.key(0), 2)
    plan = jax.jit(pibt.plan_with_order)
    # A successful push: the pusher's final write (its take) comes before the pushed agent's.
    env = line_env(2, [[0, 1], [0, 2]], goals=[[[0, 5]], [[0, 2]]])
    state = env.reset(jax.random.key(0)).replace(steps_since_goal=jnp.array([9, 0]))
    actions, order, _ = plan(env.params, state, expert)
    assert actions.tolist() == [RIGHT, RIGHT] and order.tolist() == [0, 1]
    # A failed push: the cornered agent re-reserves its cell first, then its caller takes its
    # next candidate (staying), so the caller's final write is the later one.
    env = line_env(2, [[0, 1], [0, 0]], goals=[[[0, 0]], [[0, 0]]], width=3)
    state = env.reset(jax.random.key(0)).replace(steps_since_goal=jnp.array([9, 0]))
    actions, order, _ = plan(env.params, state, expert)
    assert actions.tolist() == [NOOP, NOOP] and order.tolist() == [1, 0]


def test_unknown_tiebreak_is_refused():
    env, state = _open_room_state(0)
    for fn in (pibt.plan, pibt.plan_with_order):
        with pytest.raises(ValueError, match="tiebreak"):
            fn(env.params, state, pibt.init(jax.random.key(0), 1), tiebreak="random")
    with pytest.raises(ValueError, match="tiebreak"):
        pibt.candidates(env.params, state, tiebreak="lowest")


def test_priority_inheritance_pushes_a_lower_agent_along_a_corridor():
    # Agent 0 (high priority) at col 1 heads to col 5; agent 1 stands at col 2 with its goal at
    # col 2 (so it would stay): it is pushed ahead, and both move right together.
    env = line_env(2, [[0, 1], [0, 2]], goals=[[[0, 5]], [[0, 2]]])
    state = env.reset(jax.random.key(0)).replace(steps_since_goal=jnp.array([9, 0]))
    actions, _ = jax.jit(pibt.plan)(env.params, state, pibt.init(jax.random.key(0), 2))
    assert actions.tolist() == [RIGHT, RIGHT]


def test_backtracking_when_the_pushed_agent_is_cornered():
    # Dead end: agent 1 at col 0 cannot move away, so agent 0 at col 1 (goal col 0) must stay.
    env = line_env(2, [[0, 1], [0, 0]], goals=[[[0, 0]], [[0, 0]]], width=3)
    state = env.reset(jax.random.key(0)).replace(steps_since_goal=jnp.array([9, 0]))
    actions, _ = jax.jit(pibt.plan)(env.params, state, pibt.init(jax.random.key(0), 2))
    assert actions.tolist() == [NOOP, NOOP]


def test_idle_agents_stay_unless_pushed_and_step_off_task_cells():
    # MAPD on a 2-row corridor: agent 0 carries an order to the drop-off at (0, 0); idle agent 1
    # stands on (0, 1) in its way; idle agent 2 elsewhere stays put.
    grid = make_map(np.zeros((2, 6), bool), pickups=[(1, 1), (0, 5)], dropoffs=[(0, 0)], name="two-rows")
    inst = Instance(starts=np.array([[0, 2], [0, 1], [1, 5]]), goals=[], name="two-rows")
    env = Environment(grid, EnvConfig(num_agents=3, task="mapd"), instance=inst)
    state = env.reset(jax.random.key(0))
    drop = int(env.params.cell_goal[0, 0])
    state = state.replace(phases=jnp.array([DROPPING, IDLE, IDLE]), goals=jnp.array([drop, -1, -1]),
                          orders=jnp.array([0, -1, -1]))
    actions, order, _ = jax.jit(pibt.plan_with_order)(env.params, state, pibt.init(jax.random.key(0), 3))
    a = actions.tolist()
    assert order.tolist() == [0, 1, 2]  # the carrier, the idle agent it pushed, then the other
    assert a[0] == LEFT  # carrying an order: goes
    # Pushed off (0, 1): staying is taken, (0, 2) would be a swap, (0, 0) is agent 0's goal, so
    # it steps down onto (1, 1) (a pickup, but nobody's goal).
    assert a[1] == DOWN
    assert a[2] == NOOP  # idle and not in anyone's way
    assert_conflict_free(np.asarray(env.params.obstacles), np.asarray(state.positions), np.asarray(actions))


def test_batched_plan_equals_reference_and_nested_vmap_equals_flat():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=12, task="mapd", order_rate=0.2, initial_orders=3))
    rng = np.random.default_rng(0)
    states = [random_state(env, rng, 12, "mapd") for _ in range(6)]
    experts = [pibt.init(jax.random.key(i), 12) for i in range(6)]
    refs = [plan_with_order_reference(env.params, jax.device_get(s), jax.device_get(e)) for s, e in zip(states, experts)]
    each, each_order = np.stack([a for a, _ in refs]), np.stack([o for _, o in refs])
    batch = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    both = _both_plans("path")
    flat = jax.jit(jax.vmap(both, in_axes=(None, 0, 0)))(env.params, batch(states), batch(experts))
    for x, want in zip(flat, (each, each, each_order)):
        np.testing.assert_array_equal(np.asarray(x), want)
    nest = lambda xs: jax.tree.map(lambda x: x.reshape(2, 3, *x.shape[1:]), batch(xs))
    nested = jax.jit(jax.vmap(jax.vmap(both, in_axes=(None, 0, 0)), in_axes=(None, 0, 0)))(
        env.params, nest(states), nest(experts))
    for x, want in zip(nested, (each, each, each_order)):
        np.testing.assert_array_equal(np.asarray(x).reshape(6, 12), want)


def test_plan_compiles_once_per_shape():
    env = Environment(room_map(), EnvConfig(num_agents=6, task="mapd"))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def plan(params, state, expert):
        return pibt.plan(params, state, expert), pibt.plan_with_order(params, state, expert)

    rng = np.random.default_rng(5)
    for i in range(3):
        plan(env.params, random_state(env, rng, 6, "mapd"), pibt.init(jax.random.key(i), 6))


def test_plan_needs_distance_tables():
    env = Environment(room_map(), EnvConfig(num_agents=2, task="mapd"), distances=False)
    with pytest.raises(ValueError, match="distance tables"):
        pibt.plan(env.params, env.reset(jax.random.key(0)), pibt.init(jax.random.key(0), 2))


def test_unpacked_cell_grid_gives_the_same_actions(monkeypatch):
    """Above 32766 agents the search keeps occupants and reservations in separate arrays, and
    above 16384 the commit order is an argsort; force both paths on a small instance and compare
    with the reference (actions and commit order)."""
    env = Environment(corridor_map(), EnvConfig(num_agents=20, task="mapd"))
    rng = np.random.default_rng(9)
    states = [random_state(env, rng, 20, "mapd") for _ in range(3)]
    expert = pibt.init(jax.random.key(1), 20)
    monkeypatch.setattr(pibt, "_PACK_LIMIT", 0)
    monkeypatch.setattr(pibt, "_ORDER_PACK_LIMIT", 0)
    plan = jax.jit(_both_plans("path"))  # a fresh trace sees the patched limit
    for s in states:
        actions, ordered, commit = jax.device_get(plan(env.params, s, expert))
        ref, ref_order = plan_with_order_reference(env.params, jax.device_get(s), jax.device_get(expert))
        np.testing.assert_array_equal(actions, ref)
        np.testing.assert_array_equal(ordered, ref)
        np.testing.assert_array_equal(commit, ref_order)
