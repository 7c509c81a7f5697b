"""The jittable PIBT expert: pinned to the recursive numpy reference, conflict-free on every
map family, the documented priorities and tie-breaks, batching and compile-once.

Compilation dominates the cost of these tests, so maps are padded to shared shapes and run as
one vmapped program per setting (experts.batching), and agent counts come from a small set.
"""

from __future__ import annotations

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
from env.types import DOWN, DROPPING, IDLE, LEFT, NOOP, PICKING, RIGHT, UP, EnvConfig, EnvParams
from env.warehouse import PRESETS
from experts import pibt
from experts.batching import pad_map, stack_params
from experts.rollout import baseline_rollout
from pibt_reference import ReferencePIBT, next_positions, plan_reference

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
def _batched_plan():
    return jax.jit(jax.vmap(pibt.plan))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([1, 6, 17]))
def test_matches_reference_on_random_states(seed, n):
    rng = np.random.default_rng(seed)
    envs = _hypothesis_envs()
    states = [random_state(env, rng, n, task) for env, task in envs]
    experts = [pibt.init(jax.random.key(int(rng.integers(2**31))), n) for _ in envs]
    params = stack_params([planner_params(env.params) for env, _ in envs])
    batch = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    actions, _ = jax.device_get(_batched_plan()(params, batch(states), batch(experts)))
    for k, (env, _) in enumerate(envs):
        ref = plan_reference(env.params, jax.device_get(states[k]), jax.device_get(experts[k]))
        np.testing.assert_array_equal(actions[k], ref, err_msg=f"setting {k} ({env.grid_map.name})")
        assert_conflict_free(np.asarray(env.params.obstacles), np.asarray(states[k].positions), actions[k])


@pytest.mark.parametrize("task,n", [("mapd", 14), ("lmapf", 14), ("mapf", 10)])
def test_matches_reference_over_whole_episodes(task, n):
    """At every state of a JAX expert episode the reference chooses the same joint action, so
    the reference driving the same env (same keys) walks the identical trajectory."""
    steps = 40
    grid = corridor_map() if task == "mapf" else load_map("warehouse_tiny")
    cfg = EnvConfig(num_agents=n, max_steps=steps, task=task, order_rate=0.25 if task == "mapd" else 0.0, initial_orders=4)
    env = Environment(grid, cfg)
    run = baseline_rollout(env, steps, record=True, sample_every=1)
    out = jax.device_get(run(env.params, jax.random.split(jax.random.key(7), 1)))
    ref = ReferencePIBT.from_params(env.params)
    at = lambda tree, t: jax.tree.map(lambda x: x[t, 0], tree)
    for t in range(steps):
        actions = ref.plan(at(out.samples, t), at(out.expert_samples, t))
        np.testing.assert_array_equal(actions, out.actions[t, 0], err_msg=f"step {t}")
    np.testing.assert_array_equal(out.samples.positions[1:, 0], out.positions[1:-1, 0])
    assert out.blocked[0] == 0
    assert int(out.final.goals_reached.sum()) > 0  # the expert makes progress
    if task == "mapd":
        assert (out.samples.phases[:, 0] == IDLE).any()  # idle agents occurred (slow order stream)


# ---------------------------------------------------------------------- conflict-free rollouts
def _random_instance(grid_map, rng, n: int, goals_per_agent: int, name: str) -> Instance:
    free = np.argwhere(largest_component_mask(grid_map.free))
    starts = free[rng.choice(len(free), n, replace=False)]
    goals = [free[rng.integers(0, len(free), goals_per_agent)] for _ in range(n)]
    return Instance(starts=starts, goals=goals, name=name)


def _assert_expert_rollouts_conflict_free(envs, steps: int):
    params = stack_params([e.params for e in envs])
    keys = jax.random.split(jax.random.key(0), len(envs))
    out = jax.device_get(baseline_rollout(envs[0], steps, params_batched=True)(params, keys))
    for k, env in enumerate(envs):
        assert out.blocked[k] == 0, f"{env.grid_map.name}: {out.blocked[k]} blocked moves"
        assert out.final.collisions[k].sum() == 0
    return out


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
    out = _assert_expert_rollouts_conflict_free(envs, steps)
    assert (out.final.goals_reached.sum(axis=1) > 0).all()  # every map makes progress
    assert (out.final.phases == IDLE).any()  # idle agents did occur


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
    out = _assert_expert_rollouts_conflict_free(envs, steps)
    assert (out.final.goals_reached.sum(axis=1) > 0).all()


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


def test_candidate_order_distance_then_rotation():
    # Open 3x3 room, agent in the middle, goal at the top-left corner: UP and LEFT are both one
    # step closer; the rotation (i + t) mod 4 decides which comes first.
    grid = make_map(np.zeros((3, 3), bool), name="open")
    inst = Instance(starts=np.array([[1, 1]]), goals=[np.array([[0, 0]])], name="open")
    env = Environment(grid, EnvConfig(num_agents=1, task="lmapf"), instance=inst)
    state = env.reset(jax.random.key(0))
    firsts = []
    for t in range(4):
        order, valid = pibt.candidates(env.params, state.replace(time=jnp.int32(t)))
        assert bool(valid.all())
        order = order[0].tolist()
        assert set(order[:2]) == {LEFT, UP} and order[2] == NOOP and set(order[3:]) == {RIGHT, DOWN}
        firsts.append(order[0])
    assert firsts == [LEFT, UP, UP, LEFT]  # rank (a - 1 - t) mod 4 over LEFT 1, RIGHT 2, UP 3, DOWN 4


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
    actions, _ = jax.jit(pibt.plan)(env.params, state, pibt.init(jax.random.key(0), 3))
    a = actions.tolist()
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
    each = np.stack([plan_reference(env.params, jax.device_get(s), jax.device_get(e)) for s, e in zip(states, experts)])
    batch = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)
    flat = jax.jit(jax.vmap(pibt.plan, in_axes=(None, 0, 0)))(env.params, batch(states), batch(experts))[0]
    np.testing.assert_array_equal(np.asarray(flat), each)
    nest = lambda xs: jax.tree.map(lambda x: x.reshape(2, 3, *x.shape[1:]), batch(xs))
    nested = jax.jit(jax.vmap(jax.vmap(pibt.plan, in_axes=(None, 0, 0)), in_axes=(None, 0, 0)))(
        env.params, nest(states), nest(experts))[0]
    np.testing.assert_array_equal(np.asarray(nested).reshape(6, 12), each)


def test_plan_compiles_once_per_shape():
    env = Environment(room_map(), EnvConfig(num_agents=6, task="mapd"))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def plan(params, state, expert):
        return pibt.plan(params, state, expert)

    rng = np.random.default_rng(5)
    for i in range(3):
        plan(env.params, random_state(env, rng, 6, "mapd"), pibt.init(jax.random.key(i), 6))


def test_plan_needs_distance_tables():
    env = Environment(room_map(), EnvConfig(num_agents=2, task="mapd"), distances=False)
    with pytest.raises(ValueError, match="distance tables"):
        pibt.plan(env.params, env.reset(jax.random.key(0)), pibt.init(jax.random.key(0), 2))


def test_unpacked_cell_grid_gives_the_same_actions(monkeypatch):
    """Above 32766 agents the search keeps occupants and reservations in separate arrays; force
    that path on a small instance and compare."""
    env = Environment(corridor_map(), EnvConfig(num_agents=20, task="mapd"))
    rng = np.random.default_rng(9)
    states = [random_state(env, rng, 20, "mapd") for _ in range(3)]
    expert = pibt.init(jax.random.key(1), 20)
    packed = [np.asarray(jax.jit(pibt.plan)(env.params, s, expert)[0]) for s in states]
    monkeypatch.setattr(pibt, "_PACK_LIMIT", 0)
    plan = jax.jit(lambda p, s, e: pibt.plan(p, s, e))  # a fresh trace sees the patched limit
    for s, a in zip(states, packed):
        np.testing.assert_array_equal(np.asarray(plan(env.params, s, expert)[0]), a)
