"""Guidance graphs (experts/guidance.py) and PIBT guided by them (pibt_guidance_graph): guided costs
against a plain Dijkstra, unit weights give plain PIBT, conflict-free joint actions, a guided
teacher's labels replay its episode, guidance files, the League of Robot Runners map cells and the
first/second-half throughput of ``separ eval``."""

from __future__ import annotations

import functools
import heapq
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cli_helpers import assert_one_line_error, run_cli
from env.environment import Environment
from env.errors import InputError
from env.map_specs import load_map
from env.maps import make_map
from env.observation import make_observation_tables
from env.rollout import make_evaluation
from env.types import ACTION_DELTAS, EnvConfig
from experts import guidance, pibt, pibt_swap
from experts.policies import GuidedPIBTPolicy
from experts.registry import make_policy, make_teacher
from test_pibt import _hypothesis_envs, assert_conflict_free, planner_params, random_state


def dijkstra_reference(obstacles: np.ndarray, goal, weights: np.ndarray) -> np.ndarray:
    """Cheapest cost from every cell to ``goal`` (a heap Dijkstra over the reversed moves)."""
    h, w = obstacles.shape
    dist = np.full((h, w), guidance.UNREACHABLE, np.int64)
    dist[goal] = 0
    heap = [(0, goal)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for k, (dr, dc) in enumerate(ACTION_DELTAS[1:]):  # a move (r - dr, c - dc) -> (r, c) in direction k
            pr, pc = r - dr, c - dc
            if 0 <= pr < h and 0 <= pc < w and not obstacles[pr, pc]:
                nd = d + int(weights[k, pr, pc])
                if nd < dist[pr, pc]:
                    dist[pr, pc] = nd
                    heapq.heappush(heap, (nd, (pr, pc)))
    return dist


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 7), w=st.integers(1, 7))
def test_guided_costs_are_the_dijkstra_reference(seed, h, w):
    rng = np.random.default_rng(seed)
    obstacles = rng.random((h, w)) < 0.25
    free = np.argwhere(~obstacles)
    if len(free) == 0:
        return
    weights = rng.integers(1, 6, (4, h, w)).astype(np.int32)
    goals = free[rng.choice(len(free), min(3, len(free)), replace=False)]
    table = guidance.guided_distances(obstacles, goals, weights)
    for g, goal in enumerate(goals):
        np.testing.assert_array_equal(table[g], dijkstra_reference(obstacles, tuple(goal), weights))


def test_unit_weights_give_the_bfs_distances_and_crisscross_lanes_one_way():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=2, task="lmapf"))
    goals = np.asarray(env.params.goal_cells)
    unit = guidance.guided_distances(env.grid_map.obstacles, goals, guidance.unit(env.grid_map.obstacles))
    np.testing.assert_array_equal(unit, np.asarray(env.params.distances))
    lanes = guidance.crisscross(env.grid_map, 2, 3)
    assert lanes[1, 0, 0] == 2 and lanes[0, 0, 0] == 3 and lanes[0, 1, 0] == 2  # row 0 east, row 1 west
    assert lanes[3, 0, 0] == 2 and lanes[2, 0, 1] == 2  # column 0 south, column 1 north


@functools.lru_cache(maxsize=None)
def _guided_tables():
    """Per hypothesis env: (planner params, crisscross params) for the guided plans."""
    out = []
    for env, task in _hypothesis_envs():
        params = planner_params(env.params)
        table = guidance.guided_distances(env.grid_map.obstacles, np.asarray(env.params.goal_cells),
                                          guidance.crisscross(env.grid_map))
        out.append((params, params.replace(distances=jnp.asarray(table))))
    return out


@functools.lru_cache(maxsize=None)
def _plans():
    def plans(params, crisscross, state, expert):
        plain, _ = pibt.plan(params, state, expert)
        unit, _ = pibt.plan(params, state, expert, tiebreak=pibt.GUIDED)
        guided, _ = pibt.plan(crisscross, state, expert, tiebreak=pibt.GUIDED)
        swap_plain, _ = pibt_swap.plan(params, state, expert)
        swap_unit, _ = pibt_swap.plan(params, state, expert, tiebreak=pibt.GUIDED)
        swap_guided, _ = pibt_swap.plan(crisscross, state, expert, tiebreak=pibt.GUIDED)
        return plain, unit, guided, swap_plain, swap_unit, swap_guided

    return jax.jit(plans)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), which=st.integers(0, 5))
def test_guided_pibt_and_pibt_swap_are_the_plain_ones_on_unit_costs_and_conflict_free_on_lanes(seed, which):
    n = 12  # one agent count: one compile per map and task
    env, task = _hypothesis_envs()[which]
    params, crisscross = _guided_tables()[which]
    rng = np.random.default_rng(seed)
    state = random_state(env, rng, n, task)
    expert = pibt.init(jax.random.key(seed % 1000), n)
    plain, unit, guided, swap_plain, swap_unit, swap_guided = (
        np.asarray(a) for a in _plans()(params, crisscross, state, expert))
    np.testing.assert_array_equal(unit, plain)
    np.testing.assert_array_equal(swap_unit, swap_plain)
    assert_conflict_free(env.grid_map.obstacles, np.asarray(state.positions), guided)
    assert_conflict_free(env.grid_map.obstacles, np.asarray(state.positions), swap_guided)


def test_guided_candidates_are_ordered_by_the_tables_costs():
    # An open 3 x 3 room, the agent in the middle, a goal whose cost table (not the step count)
    # ranks the neighbours up 3, down 5, here 6, right 7, left 9: PIBT on it tries UP, DOWN,
    # staying, RIGHT, LEFT; plain PIBT on the step counts goes straight to the goal (2, 2)'s side.
    grid = make_map(np.zeros((3, 3), bool), name="room")
    env = Environment(grid, EnvConfig(num_agents=1, task="lmapf"))
    goal = int(np.flatnonzero((np.asarray(env.params.goal_cells) == [2, 2]).all(1))[0])
    state = env.reset(jax.random.key(0)).replace(positions=jnp.asarray([[1, 1]], jnp.int32),
                                                 goals=jnp.asarray([goal], jnp.int32))
    table = np.array(env.params.distances)
    table[goal] = [[8, 3, 8], [9, 6, 7], [8, 5, 0]]
    guided = env.params.replace(distances=jnp.asarray(table))
    order, valid = (np.asarray(x)[0] for x in pibt.candidates(guided, state, tiebreak=pibt.GUIDED))
    np.testing.assert_array_equal(order, [3, 4, 0, 2, 1])
    assert valid.all()
    np.testing.assert_array_equal(np.asarray(pibt.candidates(env.params, state)[0])[0, :3], [2, 4, 0])  # RIGHT, DOWN


def test_a_guided_teacher_replays_its_own_episode_when_the_policy_is_expert_driven():
    from separ_jax.model.api import SeparModel
    from separ_jax.model.config import make_config
    from separ_jax.policy import Labelled, SeparPolicy

    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=6, max_steps=24, task="mapd"))
    model = SeparModel(make_config("tiny", fov=5))
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    emit = lambda s: s.state.positions
    planner = make_policy("pibt_guidance_graph", env)
    assert isinstance(planner, GuidedPIBTPolicy)
    ref_metrics, _, ref_positions = make_evaluation(env, planner, emit=emit)(None, env.params, None, keys)
    driven = Labelled(SeparPolicy(model, 6, 5, mode="expert"), make_teacher("pibt_guidance_graph", env))
    params = model.init(jax.random.PRNGKey(0), 6)
    metrics, _, positions = make_evaluation(env, driven, emit=emit)(params, env.params, make_observation_tables(env), keys)
    np.testing.assert_array_equal(ref_positions, positions)
    assert float(np.sum(ref_metrics["goals_reached"])) > 0


def test_guidance_files_round_trip_and_bad_ones_are_one_line(tmp_path, capsys):
    grid = load_map("warehouse_tiny")
    path = str(tmp_path / "g.npz")
    weights = guidance.crisscross(grid, 1, 4)
    guidance.save(path, grid, weights)
    np.testing.assert_array_equal(guidance.load(path, grid), weights)
    with pytest.raises(InputError, match="made for another map"):
        guidance.load(path, load_map("warehouse_small"))
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(InputError, match="not a guidance file"):
        guidance.load(str(tmp_path / "text.npz"), grid)
    np.savez(tmp_path / "other.npz", weights=weights)
    with pytest.raises(InputError, match="not a separ-jax guidance file"):
        guidance.load(str(tmp_path / "other.npz"), grid)
    with pytest.raises(InputError, match="integers >= 1"):
        guidance.check_weights(np.zeros_like(weights), grid.obstacles, "w")
    base = ["eval", "--map", "warehouse_tiny", "--agents", "2", "--steps", "3", "--task", "lmapf"]
    status, _, err = run_cli(capsys, *base, "--policy", "pibt_guidance_graph", "--guidance", str(tmp_path / "nope.npz"))
    assert_one_line_error(status, err, "nope.npz: no such guidance file")
    status, _, err = run_cli(capsys, *base, "--policy", "pibt", "--guidance", path)
    assert_one_line_error(status, err, "--guidance: planner pibt reads no guidance graph")
    status, out, _ = run_cli(capsys, *base, "--policy", "pibt_guidance_graph", "--guidance", path, "--json")
    assert status == 0 and json.loads(out)["policy"] == "pibt_guidance_graph"
    assert guidance.main(["warehouse_tiny", "--out", str(tmp_path / "made.npz")]) == 0
    np.testing.assert_array_equal(guidance.load(str(tmp_path / "made.npz"), grid), guidance.crisscross(grid, 1, 3))
    assert guidance.read_record(str(tmp_path / "made.npz")) == {"design": "crisscross", "along": 1, "against": 3}


def test_the_lane_search_keeps_the_best_candidate_and_records_every_one(tmp_path):
    weights, record = guidance.search_lanes("warehouse_tiny", "lmapf", agents=8, steps=20, episodes=1, seed=1,
                                            candidates=((1, 2), (1, 6)))
    scores = [r["throughput"] for r in record["searched"]]
    best = record["searched"][int(np.argmax(scores))]
    assert len(scores) == 2 and (record["along"], record["against"]) == (best["along"], best["against"])
    np.testing.assert_array_equal(weights, guidance.crisscross(load_map("warehouse_tiny"), best["along"], best["against"]))


def test_league_of_robot_runners_maps_load_with_their_emitter_and_service_cells(shared_maps, capsys):
    status, out, _ = run_cli(capsys, "map-info", str(shared_maps / "lmapf" / "warehouse_small.map"), "--json")
    assert status == 0 and json.loads(out)["free_cells"] == 1277


def test_eval_reports_the_throughput_of_each_half_of_the_episode(capsys):
    status, out, _ = run_cli(capsys, "eval", "--policy", "expert", "--map", "warehouse_tiny", "--agents", "4",
                             "--steps", "41", "--task", "lmapf", "--episodes", "2", "--json")
    report = json.loads(out)
    first, second = report["throughput_first_half"], report["throughput_second_half"]
    assert status == 0 and first > 0 and second > 0
    assert first * 20 + second * 21 == pytest.approx(report["throughput"] * 41)


def test_marks_split_the_chunks_without_changing_the_episode():
    env = Environment(load_map("warehouse_tiny"), EnvConfig(num_agents=4, max_steps=30, task="mapd"))
    keys = jax.random.split(jax.random.key(1), 2)
    policy = make_policy("pibt", env)
    plain, done, _ = make_evaluation(env, policy, chunk=8)(None, env.params, None, keys)
    marked, done_marked, _ = make_evaluation(env, policy, chunk=8, marks=(13,))(None, env.params, None, keys)
    first13, _, _ = make_evaluation(env, policy, steps=13)(None, env.params, None, keys)
    for k in plain:
        np.testing.assert_array_equal(plain[k], marked[k])
    np.testing.assert_array_equal(marked["goals_reached@13"], first13["goals_reached"])
    np.testing.assert_array_equal(done, done_marked)


def test_the_committed_guidance_files_fit_their_maps(shared_maps):
    import pathlib

    files = sorted((pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "guidance").glob("*.npz"))
    assert len(files) == 4
    for file in files:
        grid = load_map(str(shared_maps / "lmapf" / f"{file.stem}.map"))
        record = guidance.read_record(str(file))
        np.testing.assert_array_equal(guidance.load(str(file), grid),
                                      guidance.crisscross(grid, record["along"], record["against"]))
        assert record["search"]["seed"] == 1 and len(record["searched"]) == len(guidance.LANE_COSTS)
