"""Generated training maps (env/mazegen.py): generator invariants, statistics against POGEMA's
validation maps, the ``generated:`` map specs, and training on a stream of generated mazes
(one compile across map switches, agents on the new map, reproducible and resumable)."""

from __future__ import annotations

import hashlib
import os

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from env import mazegen
from env.analysis import is_connected
from env.errors import InputError
from env.map_specs import load_map
from env.maps import GridMap, load_pogema_maps_yaml

SEEDS = st.integers(0, mazegen.MAX_SEED - 1)


# ----------------------------------------------------------------------------- generators
@settings(max_examples=40, deadline=None)
@given(seed=SEEDS)
def test_mazes_are_connected_odd_sized_lattice_walls_and_deterministic(seed):
    params = mazegen.MazeParams()
    walls = mazegen.generate("mazes", seed)
    h, w = walls.shape
    assert walls.dtype == bool and h in params.sizes and w in params.sizes
    assert is_connected(~walls)
    assert (~walls).sum() >= params.min_free
    # Walls are pillars (odd, odd) and connectors (odd, even) / (even, odd): never (even, even).
    rows, cols = np.nonzero(walls)
    assert not np.any((rows % 2 == 0) & (cols % 2 == 0))
    # The density stays below the lattice's saturation (pillars + connectors of a forest).
    assert walls.mean() <= 0.5
    assert np.array_equal(walls, mazegen.generate("mazes", seed))


@settings(max_examples=30, deadline=None)
@given(seed=SEEDS)
def test_random_maps_are_connected_and_deterministic(seed):
    params = mazegen.RandomParams()
    walls = mazegen.generate("random", seed)
    assert walls.shape[0] in params.sizes and walls.shape[1] in params.sizes
    assert is_connected(~walls) and (~walls).sum() >= params.min_free
    assert 0.0 < walls.mean() < 0.5
    assert np.array_equal(walls, mazegen.generate("random", seed))


def test_seeds_give_different_maps_and_the_families_are_apart():
    mazes = [mazegen.generate("mazes", s) for s in range(20)]
    assert len({m.tobytes() + bytes(m.shape) for m in mazes}) == 20
    a, b = mazegen.generate("random", 3), mazegen.generate("random", 4)
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_the_prng_is_pinned():
    # A seed must name the same map on every machine and NumPy: the stream is plain integers,
    # SplitMix64's reference sequence (state 0: 0xe220a8397b1dcdaf, 0x6e789e6aa1b965f4).
    rng = mazegen.SplitMix64()
    rng.state = 0
    assert [rng.next(), rng.next()] == [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4]
    assert sorted(mazegen.SplitMix64(7).sample(10, 10).tolist()) == list(range(10))
    # Two maps pinned bit for bit: a change of the generator changes what every seed names.
    for family, shape, walls, digest in (("mazes", (21, 19), 147, "8f20ab05d3983619"),
                                         ("random", (21, 19), 110, "044ee1b5a0bd1e3f")):
        grid = mazegen.generate(family, 12345)
        assert grid.shape == shape and grid.sum() == walls
        assert hashlib.sha256(grid.tobytes()).hexdigest()[:16] == digest


def test_bad_parameters_are_input_errors():
    with pytest.raises(InputError, match="odd"):
        mazegen.MazeParams(sizes=(18,), height_weights=(1.0,), width_weights=(1.0,))
    with pytest.raises(InputError, match="min_free"):
        mazegen.MazeParams(min_free=10_000)
    with pytest.raises(InputError, match="seed"):
        mazegen.generate("mazes", -1)
    with pytest.raises(InputError, match="family"):
        mazegen.generate("caves", 0)


# ----------------------------------------------------------------------------- statistics
@pytest.mark.parametrize("family", ["mazes", "random"])
def test_statistics_match_the_validation_maps(shared_maps, family):
    generated = mazegen.summarize(mazegen.generate(family, s) for s in range(256))
    validation = mazegen.summarize(load_pogema_maps_yaml(str(shared_maps / family / "maps.yaml")).values())
    tolerance = {"height": 0.5, "width": 0.5, "density": 0.02, "free_cells": 12.0, "l_corr": 0.2, "v_e": 0.004}
    for name, tol in tolerance.items():
        assert abs(generated[name][0] - validation[name][0]) <= tol, (name, generated[name], validation[name])
    assert generated["largest_component"] == (1.0, 0.0)
    assert abs(generated["density"][1] - validation["density"][1]) <= 0.02


def test_no_generated_maze_is_a_validation_maze_with_walls(shared_maps):
    validation = {m.to_string() for m in load_pogema_maps_yaml(str(shared_maps / "mazes" / "maps.yaml")).values()
                  if m.obstacles.any()}
    for seed in range(512):
        assert load_map(f"generated:mazes:{seed}").to_string() not in validation, seed


# ----------------------------------------------------------------------------- specs
def test_specs_name_generated_maps():
    m = load_map("generated:mazes:7")
    assert isinstance(m, GridMap) and m.name == "generated:mazes:7"
    assert np.array_equal(m.obstacles, mazegen.generate("mazes", 7))
    assert m.start_mask.sum() == m.goal_mask.sum() == m.num_free  # every free cell
    held_out = load_map("generated:mazes")
    assert held_out.name == "generated:mazes:0" and np.array_equal(held_out.obstacles, mazegen.generate("mazes", 0))
    assert load_map("generated:random:3").name == "generated:random:3"
    assert mazegen.parse_spec("generated:random") == ("random", None)
    assert mazegen.is_stream("generated:mazes") and not mazegen.is_stream("generated:mazes:1")
    assert not mazegen.is_stream("warehouse_small") and not mazegen.is_stream("generated:nope")


@pytest.mark.parametrize("spec", ["generated:", "generated:maze", "generated:mazes:", "generated:mazes:-1",
                                  "generated:mazes:1:2", "generated:mazes:x", "generated:mazes:9223372036854775808",
                                  "generated:Mazes", "generated:mazes: 1", "generated:mazes:\u0663"])
def test_bad_specs_are_one_line_errors_naming_the_spec(spec):
    with pytest.raises(InputError) as e:
        load_map(spec)
    message = str(e.value)
    assert "\n" not in message and message.startswith(" ".join(spec.split()))


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=30))
def test_the_parser_raises_nothing_but_input_errors(text):
    for spec in (mazegen.PREFIX + text, "generated:mazes:" + text, "generated:" + text + ":1"):
        try:
            result = load_map(spec)
        except InputError as e:
            assert "\n" not in str(e)
        else:
            assert isinstance(result, GridMap) and result.name.startswith(mazegen.PREFIX)


def test_config_checks_the_spec():
    from separ_jax.config import resolve_config

    config = resolve_config("smoke", None, ["env.map=generated:mazes", "env.task=lmapf"])
    assert config.env.map == "generated:mazes"
    with pytest.raises(InputError, match="env.map: generated:caves"):
        resolve_config("smoke", None, ["env.map=generated:caves"])


# ----------------------------------------------------------------------------- streams
@settings(max_examples=20, deadline=None)
@given(seed=SEEDS)
def test_stream_maps_have_one_shape_and_fixed_start_and_goal_sets(seed):
    params = mazegen.MazeParams()
    grid = mazegen.stream_map("mazes", seed)
    walls = mazegen.generate("mazes", seed)
    h, w = walls.shape
    assert grid.obstacles.shape == params.max_shape
    assert np.array_equal(grid.obstacles[:h, :w], walls) and grid.obstacles[h:].all() and grid.obstacles[:, w:].all()
    assert grid.start_mask.sum() == grid.goal_mask.sum() == params.min_free
    assert not (grid.start_mask & grid.obstacles).any() and not (grid.goal_mask & grid.obstacles).any()
    again = mazegen.stream_map("mazes", seed)
    assert np.array_equal(again.start_mask, grid.start_mask) and np.array_equal(again.goal_mask, grid.goal_mask)


def test_stream_seeds_are_held_out_and_distinct():
    seeds = [mazegen.stream_seed(s, i) for s in (0, 1, -1, 2**31, 2**40) for i in range(0, 50, 5)]
    assert len(set(seeds)) == len(seeds) and min(seeds) >= mazegen.STREAM_BASE and max(seeds) < mazegen.MAX_SEED
    assert mazegen.stream_seed(3, 10) == mazegen.stream_seed(3, 10)
    seed = mazegen.stream_seed(0, 0)  # every training map is nameable as a spec
    assert load_map(f"generated:mazes:{seed}").name == f"generated:mazes:{seed}"


STREAM = ["chunk=1", "iterations=3", "checkpoint_every=1", "env.map=generated:mazes", "env.task=lmapf"]


def stream_config(*extra):
    from separ_jax.config import resolve_config

    return resolve_config("smoke", None, [*STREAM, *extra])


@pytest.fixture(scope="module")
def stream_trainer():
    """One smoke-sized trainer on the maze stream: its chunk compiles once for the module."""
    from separ_jax.train import Trainer

    return Trainer(stream_config())


def _on_free_distinct_cells(positions, grid: GridMap) -> bool:
    pos = np.asarray(positions).reshape(-1, positions.shape[-2], 2)  # [B, N, 2]
    free = ~grid.obstacles[pos[..., 0], pos[..., 1]]
    distinct = all(len({tuple(p) for p in env}) == len(env) for env in pos)
    return bool(free.all()) and distinct


def test_switching_maps_restarts_the_streams_on_the_new_map(stream_trainer):
    trainer = stream_trainer
    runner = trainer.init(jax.random.PRNGKey(0))
    seed = mazegen.stream_seed(0, 7)
    params, _ = trainer.stream_params(seed)
    grid = mazegen.stream_map("mazes", seed)
    switched = trainer.switch_map(runner, params)
    for stream in (switched.policy, switched.expert):
        assert _on_free_distinct_cells(stream.env.positions, grid)
        assert grid.start_mask[np.asarray(stream.env.positions)[..., 0], np.asarray(stream.env.positions)[..., 1]].all()
        assert (np.asarray(stream.env.time) == 0).all()
    assert np.array_equal(np.asarray(switched.iteration), np.asarray(runner.iteration))
    assert not np.array_equal(np.asarray(switched.key), np.asarray(runner.key))


def test_the_chunk_compiles_once_across_map_switches(stream_trainer, monkeypatch):
    trainer = stream_trainer
    traces = []  # the iteration body runs in Python only while tracing
    original = trainer.iteration
    monkeypatch.setattr(trainer, "iteration", lambda *a: (traces.append(1), original(*a))[1])
    runner = trainer.init(jax.random.PRNGKey(0))
    before = trainer._chunk._cache_size()
    grids = []
    for i in range(3):
        seed = mazegen.stream_seed(0, i)
        runner, metrics = trainer.run_chunk(runner, 1, map_seed=seed)
        grids.append(mazegen.stream_map("mazes", seed))
        # After the chunk every agent stands on a free cell of the chunk's map (not the previous one's).
        assert _on_free_distinct_cells(runner.policy.env.positions, grids[-1])
        assert np.isfinite(np.asarray(metrics["loss"])).all()
    assert len({g.obstacles.tobytes() for g in grids}) == 3  # three different maps
    assert len(traces) <= 1 and trainer._chunk._cache_size() <= before + 1
    with pytest.raises(ValueError, match="not a map stream"):
        from separ_jax.train import Trainer

        Trainer(stream_config("env.map=warehouse_tiny", "env.task=mapd")).run_chunk(runner, 1, map_seed=1)


def _train(config, out, trainer, **kw):
    from separ_jax.driver import run_training

    return run_training(config, str(out), log=lambda _m: None, progress_stream=open(os.devnull, "w"),
                        trainer=trainer, **kw)


def _params_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_a_stream_run_is_reproducible_and_resumes_on_the_same_maps(tmp_path, stream_trainer):
    from separ_jax.progress import read_metrics

    straight = _train(stream_config(), tmp_path / "straight", stream_trainer)
    again = _train(stream_config(), tmp_path / "again", stream_trainer)
    assert _params_equal(straight.runner.params, again.runner.params)
    _train(stream_config(), tmp_path / "split", stream_trainer, stop_after=1)
    resumed = _train(stream_config(), tmp_path / "split", stream_trainer, resume=True)
    assert resumed.iterations == straight.iterations == 3
    assert _params_equal(straight.runner.params, resumed.runner.params)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "agent_steps_per_s"} for r in rows]
    assert strip(read_metrics(str(tmp_path / "straight" / "metrics.jsonl"))) == \
        strip(read_metrics(str(tmp_path / "split" / "metrics.jsonl")))
    other = _train(stream_config("seed=1"), tmp_path / "other", stream_trainer)  # other seed: other maps
    assert not _params_equal(straight.runner.params, other.runner.params)
    # The run's last map is the one of its seed and last chunk (agents stand on its free cells).
    assert _on_free_distinct_cells(straight.runner.policy.env.positions,
                                   mazegen.stream_map("mazes", mazegen.stream_seed(0, 2)))
