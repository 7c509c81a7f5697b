"""The memory guard of the per-map tables and the bounded goal set (``EnvConfig.max_goal_cells``)."""

from __future__ import annotations

import time
import tracemalloc

import jax
import numpy as np
import pytest

from env import analysis
from env.environment import (DEFAULT_MEMORY_BUDGET, MEMORY_BUDGET_VAR, Environment, Instance, parse_bytes,
                             resolve_memory_budget, table_bytes)
from env.errors import InputError
from env.map_specs import load_map
from env.maps import GridMap, from_array, parse_pogema_string
from env.rollout import make_evaluation
from env.types import EnvConfig
from experts.registry import make_policy

from cli_helpers import assert_one_line_error, assert_one_line_input_error, run_cli


@pytest.fixture(autouse=True)
def _no_budget_from_the_shell(monkeypatch):
    """A budget set in the caller's shell must not change what these tests build."""
    monkeypatch.delenv(MEMORY_BUDGET_VAR, raising=False)


def room(n: int, name: str = "room") -> GridMap:
    """An ``n x n`` map without obstacles."""
    return from_array(np.zeros((n, n), bool), name=name)


# ----------------------------------------------------------------------------- the guard


def test_tables_over_the_budget_fail_fast_with_the_bytes():
    grid = room(64, "room64")
    cfg = EnvConfig(num_agents=4, max_steps=4, task="lmapf")
    need = table_bytes((64, 64), 64 * 64)
    t0 = time.perf_counter()
    with pytest.raises(InputError) as e:
        Environment(grid, cfg, memory_budget="16M")
    seconds = time.perf_counter() - t0
    assert seconds < 1.0, seconds
    assert_one_line_input_error(e, "room64", f"{need:,} B", "4,096 goal cells x 64 x 64 x 4 B", "16.0 MiB", "max_goal_cells",
             MEMORY_BUDGET_VAR)
    # The same map fits a larger budget, and a bounded goal set fits the small one.
    assert Environment(grid, cfg, memory_budget=need).params.distances.shape == (4096, 64, 64)
    small = Environment(grid, EnvConfig(num_agents=4, max_steps=4, task="lmapf", max_goal_cells=64), memory_budget="16M")
    assert small.params.distances.shape == (64, 64, 64)


def test_budget_from_the_environment_variable(monkeypatch):
    grid = room(64)
    cfg = EnvConfig(num_agents=4, max_steps=4, task="lmapf")
    monkeypatch.setenv(MEMORY_BUDGET_VAR, "16M")
    with pytest.raises(InputError) as e:
        Environment(grid, cfg)
    assert_one_line_input_error(e, "16.0 MiB")
    assert Environment(grid, cfg, memory_budget="1G").memory_budget == 1 << 30  # the argument wins
    monkeypatch.setenv(MEMORY_BUDGET_VAR, "lots")
    with pytest.raises(InputError) as e:
        Environment(grid, cfg)
    assert_one_line_input_error(e, MEMORY_BUDGET_VAR, "'lots'")
    monkeypatch.delenv(MEMORY_BUDGET_VAR)
    assert resolve_memory_budget() == DEFAULT_MEMORY_BUDGET == 4 << 30


def test_parse_bytes():
    assert parse_bytes(123) == 123
    assert parse_bytes("4096") == 4096
    assert parse_bytes("512M") == parse_bytes("512MiB") == parse_bytes("512 mb") == 512 << 20
    assert parse_bytes("8G") == parse_bytes("8GiB") == 8 << 30
    assert parse_bytes("1.5k") == 1536
    for bad in ("", "-1", "0", "8X", "G", True):
        with pytest.raises(InputError):
            parse_bytes(bad)


def test_cli_eval_on_a_large_empty_npy_is_assert_one_line_input_error(capsys, tmp_path):
    npy = tmp_path / "E.npy"
    np.save(npy, np.zeros((300, 300), bool))
    t0 = time.perf_counter()
    status, _, err = run_cli(capsys, "eval", "--policy", "expert", "--map", str(npy), "--agents", "4", "--steps", "4",
                             "--task", "lmapf")
    seconds = time.perf_counter() - t0
    assert_one_line_error(status, err, "E.npy", "90,000 goal cells x 300 x 300 x 4 B", "30.2 GiB", "4.0 GiB",
                          "max_goal_cells")
    assert seconds < 1.0, seconds


def test_mapd_and_instances_are_guarded_too():
    # An instance's own goals are not subsampled: the message offers the other ways out.
    grid = room(32)
    cells = np.argwhere(np.ones((32, 32), bool))
    inst = Instance(starts=cells[:2], goals=[cells[2:600], cells[600:1000]], name="inst")
    cfg = EnvConfig(num_agents=2, max_steps=4, task="lmapf", max_goal_cells=8)
    with pytest.raises(InputError) as e:
        Environment(grid, cfg, instance=inst, memory_budget="1M")
    msg = assert_one_line_input_error(e, "998 goal cells x 32 x 32 x 4 B")
    assert "--max-goal-cells" not in msg
    assert Environment(grid, cfg, instance=inst).params.goal_cells.shape[0] == 998  # max_goal_cells ignored


# ----------------------------------------------------------------------------- max_goal_cells


MARKED = parse_pogema_string(
    "\n".join([
        "..$$....#.......",
        ".##.###.#.####..",
        "..@@....#.....$.",
        "###.###.###.###.",
        "......!.........",
        ".####.####.####.",
        "..$$..@@..$$....",
        "#######.#######.",
        "........#.......",
    ]),
    name="marked",
)


@pytest.mark.parametrize("task", ["lmapf", "mapf"])
def test_default_keeps_every_eligible_goal_cell(task):
    base = Environment(MARKED, EnvConfig(num_agents=4, max_steps=4, task=task))
    zero = Environment(MARKED, EnvConfig(num_agents=4, max_steps=4, task=task, max_goal_cells=0))
    huge = Environment(MARKED, EnvConfig(num_agents=4, max_steps=4, task=task, max_goal_cells=10_000))
    eligible = np.argwhere(analysis.largest_component_mask(MARKED.free) & MARKED.goal_mask)
    for env in (base, zero, huge):
        np.testing.assert_array_equal(env.params.goal_cells, eligible)
        np.testing.assert_array_equal(env.params.distances, base.params.distances)
        np.testing.assert_array_equal(env.params.cell_goal, base.params.cell_goal)


def test_max_goal_cells_bounds_the_goal_set():
    grid = room(64)
    cfg = EnvConfig(num_agents=8, max_steps=16, task="lmapf", max_goal_cells=16)
    env = Environment(grid, cfg)
    cells = np.asarray(env.params.goal_cells)
    assert env.params.distances.shape == (16, 64, 64)
    assert len({tuple(c) for c in cells}) == 16
    flat = cells[:, 0] * 64 + cells[:, 1]
    assert (np.diff(flat) > 0).all()  # row-major order, as the full set
    # Well spread: a Hilbert run of 256 cells is a 16x16 block, so each block holds one goal.
    blocks = (cells[:, 0] // 16) * 4 + cells[:, 1] // 16
    assert sorted(blocks.tolist()) == list(range(16))
    # Deterministic: the same map and value give the same set.
    np.testing.assert_array_equal(Environment(grid, cfg).params.goal_cells, cells)
    # cell_goal indexes the subset; the distance rows are the subset's own BFS.
    assert int((np.asarray(env.params.cell_goal) >= 0).sum()) == 16
    np.testing.assert_array_equal(env.params.distances, analysis.bfs_distances(grid.free, cells))
    # Sampled goals stay inside the subset over a rollout.
    state = env.reset(jax.random.key(0))
    assert ((state.goals >= 0) & (state.goals < 16)).all()


def test_max_goal_cells_on_a_map_with_markers_keeps_eligible_cells():
    env = Environment(MARKED, EnvConfig(num_agents=4, max_steps=4, task="lmapf", max_goal_cells=5))
    cells = np.asarray(env.params.goal_cells)
    assert cells.shape == (5, 2)
    assert MARKED.goal_mask[cells[:, 0], cells[:, 1]].all()


def test_max_goal_cells_validation():
    for bad in (-1, 1.5, "8", True):
        with pytest.raises(InputError) as e:
            EnvConfig(task="lmapf", max_goal_cells=bad)
        assert_one_line_input_error(e, "max_goal_cells")
    with pytest.raises(InputError) as e:
        Environment(room(8), EnvConfig(num_agents=6, max_steps=4, task="mapf", max_goal_cells=5))
    assert_one_line_input_error(e, "max_goal_cells", "6 agents", "mapf")
    env = Environment(room(8), EnvConfig(num_agents=6, max_steps=4, task="mapf", max_goal_cells=6))
    goals = np.asarray(env.reset(jax.random.key(1)).goals)
    assert sorted(goals.tolist()) == list(range(6))  # six goal cells, one distinct goal each
    # lmapf may repeat goals, so fewer goal cells than agents is fine there.
    assert Environment(room(8), EnvConfig(num_agents=6, max_steps=4, task="lmapf", max_goal_cells=2)).params.goal_cells.shape == (2, 2)


def test_mapd_ignores_max_goal_cells():
    grid = load_map("warehouse_tiny")
    a = Environment(grid, EnvConfig(num_agents=2, task="mapd"))
    b = Environment(grid, EnvConfig(num_agents=2, task="mapd", max_goal_cells=1))
    np.testing.assert_array_equal(a.params.goal_cells, b.params.goal_cells)


def test_hilbert_index_is_a_curve():
    cells = np.argwhere(np.ones((16, 16), bool))
    d = analysis.hilbert_index(cells, 16)
    assert sorted(d.tolist()) == list(range(256))
    path = cells[np.argsort(d)]
    assert (np.abs(np.diff(path, axis=0)).sum(axis=1) == 1).all()  # consecutive cells are neighbours


# ----------------------------------------------------------------------------- BFS memory


def test_bfs_working_memory_is_bounded_by_its_estimate():
    free = np.ones((120, 120), bool)
    sources = np.argwhere(free)[::48]  # 300 sources: several chunks
    tracemalloc.start()
    try:
        out = analysis.bfs_distances(free, sources)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert out.shape == (300, 120, 120)
    extra = peak - out.nbytes
    assert extra <= analysis.bfs_working_bytes((120, 120), 300), extra
    assert analysis.bfs_working_bytes((120, 120), 300) < 20 << 20  # one chunk, not G of them


# ----------------------------------------------------------------------------- a real large map


def test_den520d_builds_with_max_goal_cells(shared_maps):
    grid = load_map(str(shared_maps / "movingai" / "den520d.map"))
    cfg = EnvConfig(num_agents=16, max_steps=16, task="lmapf")
    t0 = time.perf_counter()
    with pytest.raises(InputError) as e:  # every free cell: 7.4 GB of table, refused by the 4 GiB default
        Environment(grid, cfg)
    assert time.perf_counter() - t0 < 1.0
    assert_one_line_input_error(e, "den520d.map", "28,178 goal cells x 257 x 256 x 4 B", "max_goal_cells")
    t0 = time.perf_counter()
    env = Environment(grid, EnvConfig(num_agents=16, max_steps=16, task="lmapf", max_goal_cells=512))
    seconds = time.perf_counter() - t0
    assert env.params.distances.shape == (512, 257, 256)
    assert seconds < 20.0, seconds  # about 2 s on one core
    metrics, _, _ = make_evaluation(env, make_policy("pibt", env), 16)(None, env.params, None,
                                                                     jax.random.split(jax.random.key(0), 1))
    assert int(metrics["steps"][0]) == 16
    assert int(np.asarray(metrics["collisions"]).sum()) == 0  # PIBT's joint moves are conflict-free
