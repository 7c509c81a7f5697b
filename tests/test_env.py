"""The environment: invariants under random actions, task semantics with known answers,
determinism, compile-once, and bad input."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env.environment import Environment, Instance
from env.errors import InputError
from env.maps import make_map, parse_pogema_string
from env.orders import parse_orders_csv
from env.types import DOWN, DROPPING, IDLE, LEFT, NOOP, PICKING, RIGHT, UP, EnvConfig

ROOM = """
.......
.#.#.#.
.......
.#.#.#.
.......
"""


def room_map(with_tasks: bool = True):
    grid = parse_pogema_string(ROOM, name="room")
    if not with_tasks:
        return grid
    return make_map(grid.obstacles, pickups=[(1, 0), (1, 2), (3, 4), (3, 6)], dropoffs=[(0, 3), (4, 3)], name="room")


def rollout(env: Environment, key, steps: int, actions=None):
    """Jitted scan of random (or given ``[T, N]``) actions; returns stacked states and infos."""
    if actions is None:
        actions = -jnp.ones((steps, env.num_agents), jnp.int32)
    return _rollout_fn(env)(env.params, key, jnp.asarray(actions, jnp.int32))


@functools.lru_cache(maxsize=None)
def _rollout_fn(env: Environment):
    @jax.jit
    def run(params, key, actions):
        k0, key = jax.random.split(key)
        state = env.reset(k0, params)

        def body(carry, a):
            state, key = carry
            key, k_act, k_step = jax.random.split(key, 3)
            a = jnp.where(a < 0, jax.random.randint(k_act, (env.num_agents,), 0, 5), a)
            nxt, reward, done, info = env.step(k_step, state, a, params)
            return (nxt, key), (state, nxt, reward, done, info)

        _, out = jax.lax.scan(body, (state, key), actions)
        return out

    return run


@functools.lru_cache(maxsize=None)
def cached_env(task: str, rule: str, n: int, order_rate: float = 0.0):
    cfg = EnvConfig(num_agents=n, max_steps=40, task=task, collision=rule, order_rate=order_rate, initial_orders=1)
    return Environment(room_map(), cfg)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    task=st.sampled_from(["mapf", "lmapf", "mapd"]),
    rule=st.sampled_from(["stay", "pogema_soft"]),
    n=st.sampled_from([1, 12]),
    order_rate=st.sampled_from([0.0, 0.2]),
)
def test_invariants_under_random_actions(seed, task, rule, n, order_rate):
    env = cached_env(task, rule, n, order_rate if task == "mapd" else 0.0)
    before, after, reward, done, info = jax.device_get(rollout(env, jax.random.key(seed), 40))
    obstacles = np.asarray(env.params.obstacles)
    for t in range(40):
        p, q = before.positions[t], after.positions[t]
        assert len({tuple(x) for x in q}) == n, "two agents share a cell"
        assert not obstacles[q[:, 0], q[:, 1]].any(), "an agent is on an obstacle"
        step = np.abs(q - p).sum(1)
        assert (step <= 1).all()
        for i in np.flatnonzero(step):
            for j in np.flatnonzero(step):
                assert not ((q[i] == p[j]).all() and (q[j] == p[i]).all()), "swap"
        if task == "mapd":
            # Orders are conserved: every order handed out is in progress or delivered.
            assert after.orders_assigned[t] == (after.orders[t] >= 0).sum() + after.deliveries[t].sum()
            assert ((after.orders[t] >= 0) == (after.phases[t] != IDLE)).all()
            assert ((after.goals[t] >= 0) == (after.phases[t] != IDLE)).all()
        assert after.collisions[t].sum() == before.collisions[t].sum() + info.blocked[t].sum()
    assert after.time[-1] == 40 and bool(done[-1]) and bool(info.truncated[-1])


def test_step_compiles_once_per_config():
    env = cached_env("mapd", "stay", 5)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, actions, params):
        return env.step(key, state, actions, params)

    state = env.reset(jax.random.key(0))
    for t in range(5):
        state, *_ = step(jax.random.key(t), state, jnp.full((5,), t % 5, jnp.int32), env.params)
    # A second environment with the same config and map shapes reuses the compiled step.
    other = Environment(room_map(), env.config)
    state = other.reset(jax.random.key(1), other.params)
    step(jax.random.key(9), state, jnp.zeros((5,), jnp.int32), other.params)


def test_deterministic_given_the_key():
    env = cached_env("lmapf", "stay", 5)
    a = jax.device_get(rollout(env, jax.random.key(3), 30))
    b = jax.device_get(rollout(env, jax.random.key(3), 30))
    c = jax.device_get(rollout(env, jax.random.key(4), 30))
    chex.assert_trees_all_equal(a, b)
    assert not np.array_equal(a[1].positions, c[1].positions)


def corridor_env(goal_reward="split", reward_mode="individual", n=1, starts=((0, 2),), **kw):
    grid = make_map(np.zeros((1, 5), bool), pickups=[(0, 4)], dropoffs=[(0, 0)], name="line")
    cfg = EnvConfig(num_agents=n, max_steps=10, task="mapd", goal_reward=goal_reward, reward_mode=reward_mode, **kw)
    return Environment(grid, cfg, instance=Instance(starts=np.array(starts), goals=[], name="line"))


def test_mapd_pickup_then_delivery_known_answer():
    env = corridor_env()
    plan = [RIGHT, RIGHT, LEFT, LEFT, LEFT, LEFT]
    before, after, reward, done, info = jax.device_get(rollout(env, jax.random.key(0), 6, np.array(plan)[:, None]))
    assert before.phases[0, 0] == PICKING
    np.testing.assert_allclose(reward[:, 0], [-0.3, 4.7, -0.3, -0.3, -0.3, 4.7], rtol=1e-6)
    assert after.phases[1, 0] == DROPPING and after.deliveries[5, 0] == 1
    assert after.phases[5, 0] == PICKING  # took the next order at once
    assert after.goals_reached[5, 0] == 2 and after.orders_assigned[5] == 2
    metrics = env.metrics(jax.tree.map(lambda x: x[5], after))
    assert float(metrics["throughput"]) == pytest.approx(2 / 6)
    assert float(metrics["deliveries_per_step"]) == pytest.approx(1 / 6)


def test_mapd_final_reward_and_collision_penalty():
    env = corridor_env(goal_reward="final")
    _, _, reward, _, _ = jax.device_get(rollout(env, jax.random.key(0), 7, np.array([RIGHT, RIGHT, RIGHT, LEFT, LEFT, LEFT, LEFT])[:, None]))
    np.testing.assert_allclose(reward[:, 0], [-0.3, -0.3, -2.3, -0.3, -0.3, -0.3, 9.7], rtol=1e-6)


def test_reward_modes():
    plan = np.array([[RIGHT, NOOP], [RIGHT, UP]])
    individual = jax.device_get(rollout(corridor_env(n=2, starts=((0, 2), (0, 0))), jax.random.key(0), 2, plan)[2])
    np.testing.assert_allclose(individual, [[-0.3, -0.3], [4.7, -2.3]], rtol=1e-6)
    glob = jax.device_get(rollout(corridor_env(n=2, starts=((0, 2), (0, 0)), reward_mode="global"), jax.random.key(0), 2, plan)[2])
    np.testing.assert_allclose(glob, individual.mean(1, keepdims=True).repeat(2, 1), rtol=1e-6)
    part = jax.device_get(rollout(corridor_env(n=2, starts=((0, 2), (0, 0)), reward_mode="partial", reward_alpha=0.25), jax.random.key(0), 2, plan)[2])
    np.testing.assert_allclose(part, 0.25 * individual + 0.75 * individual[:, ::-1], rtol=1e-6)


def test_order_file_release_and_exhaustion():
    grid = make_map(np.zeros((1, 5), bool), name="line")
    orders = parse_orders_csv("pickup_row,pickup_col,drop_row,drop_col,release\n0,4,0,0,2\n", grid, name="o.csv")
    cfg = EnvConfig(num_agents=2, max_steps=12, task="mapd")
    env = Environment(grid, cfg, orders=orders, instance=Instance(starts=np.array([[0, 1], [0, 2]]), goals=[]))
    state = env.reset(jax.random.key(0))
    assert (np.asarray(state.phases) == IDLE).all()  # nothing released at step 0
    plan = np.array([[NOOP, NOOP], [NOOP, NOOP], [NOOP, RIGHT], [NOOP, RIGHT], [NOOP, LEFT], [NOOP, LEFT], [NOOP, LEFT], [NOOP, LEFT]])
    before, after, _, _, _ = jax.device_get(rollout(env, jax.random.key(0), len(plan), plan))
    # Released at step 2: agent 0 (lowest index) takes it.
    assert after.phases[1].tolist() == [PICKING, IDLE]
    assert after.orders_assigned[-1] == 1  # exhausted: no more orders, nobody crashes
    assert (after.phases[-1] != DROPPING).all()


def test_lmapf_sampled_goal_is_never_the_current_cell():
    env = cached_env("lmapf", "stay", 12)
    before, after, _, _, info = jax.device_get(rollout(env, jax.random.key(1), 40))
    cells = np.asarray(env.params.goal_cells)
    for t in range(40):
        assert not (cells[after.goals[t]] == after.positions[t]).all(1).any()


def test_lmapf_goal_sequences_cycle():
    grid = make_map(np.zeros((1, 3), bool), name="line3")
    inst = Instance(starts=np.array([[0, 0]]), goals=[np.array([[0, 1], [0, 2]])])
    env = Environment(grid, EnvConfig(num_agents=1, max_steps=10, task="lmapf"), instance=inst)
    _, after, _, _, info = jax.device_get(rollout(env, jax.random.key(0), 3, np.array([[RIGHT], [RIGHT], [LEFT]])))
    cells = np.asarray(env.params.goal_cells)[after.goals[:, 0]]
    assert cells.tolist() == [[0, 2], [0, 1], [0, 2]]  # wraps around after the last goal
    assert after.goals_reached[-1, 0] == 3


def test_mapf_terminates_when_all_on_goal():
    grid = make_map(np.zeros((1, 4), bool), name="line4")
    inst = Instance(starts=np.array([[0, 0], [0, 3]]), goals=[np.array([[0, 1]]), np.array([[0, 2]])])
    env = Environment(grid, EnvConfig(num_agents=2, max_steps=10, task="mapf"), instance=inst)
    _, after, reward, done, info = jax.device_get(rollout(env, jax.random.key(0), 2, np.array([[RIGHT, NOOP], [NOOP, LEFT]])))
    assert done.tolist() == [False, True] and info.terminated.tolist() == [False, True]
    assert not info.truncated.any()
    m = env.metrics(jax.tree.map(lambda x: x[-1], after))
    assert bool(m["success"]) and int(m["soc"]) == 3 and int(m["makespan"]) == 2


# ----------------------------------------------------------------------------- bad input
def test_more_agents_than_free_cells():
    with pytest.raises(InputError, match="room: 100 agents but only"):
        Environment(room_map(False), EnvConfig(num_agents=100, task="lmapf"))


def test_unreachable_goal_is_rejected_at_build_time():
    grid = parse_pogema_string("..#..", name="split")
    inst = Instance(starts=np.array([[0, 0]]), goals=[np.array([[0, 4]])], name="scen")
    with pytest.raises(InputError, match=r"scen: agent 0's goal \(0, 4\) is unreachable from its start \(0, 0\)"):
        Environment(grid, EnvConfig(num_agents=1, task="mapf"), instance=inst)


@pytest.mark.parametrize(
    "starts,message",
    [([[0, 2]], "start \\(0, 2\\) is an obstacle"), ([[0, 9]], "outside"), ([[0, 0], [0, 0]], "share a start cell")],
)
def test_bad_instance_starts(starts, message):
    grid = parse_pogema_string("..#..", name="split")
    inst = Instance(starts=np.array(starts), goals=[np.array([[0, 1]])] * len(starts), name="scen")
    with pytest.raises(InputError, match=message):
        Environment(grid, EnvConfig(num_agents=len(starts), task="mapf"), instance=inst)


def test_mapd_needs_pickups_and_dropoffs():
    with pytest.raises(InputError, match="room: task mapd needs pickup and drop-off cells"):
        Environment(room_map(False), EnvConfig(num_agents=2, task="mapd"))


@pytest.mark.parametrize(
    "field,value", [("task", "mapx"), ("collision", "hard"), ("num_agents", 0), ("reward_alpha", 2.0), ("goal_reward", "x")]
)
def test_bad_config_values(field, value):
    with pytest.raises(InputError, match=f"env config: {field}"):
        EnvConfig(**{field: value})


@pytest.mark.parametrize(
    "text,message",
    [
        ("0,4,0,0\n0,4,0\n", "o.csv: line 2: expected 4 or 5 fields"),
        ("0,4,0,x\n", "o.csv: line 1: fields must be integers"),
        ("0,4,0,0\n0,9,0,0\n", r"o.csv: line 2: pickup \(0, 9\) is outside"),
        ("a,b,c,d\n0,2,0,0\n", r"o.csv: line 2: pickup \(0, 2\) is an obstacle"),
        ("0,1,0,0,-1\n", "o.csv: line 1: release step must be in 0.."),
        ("pickup_row,pickup_col,drop_row,drop_col\n", "o.csv: no orders"),
    ],
)
def test_bad_order_rows(text, message):
    grid = parse_pogema_string("..#..", name="split")
    with pytest.raises(InputError, match=message):
        parse_orders_csv(text, grid, name="o.csv")
