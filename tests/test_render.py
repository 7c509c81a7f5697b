"""Rendering: text known answer, PNG/GIF files of a tiny episode, atomic writes, ``separ render``."""

from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from env import render
from env.environment import Environment
from env.errors import InputError
from env.maps import make_map
from env.types import DROPPING, IDLE, PICKING, EnvConfig
from cli_helpers import assert_one_line_error, run_cli

PIL = pytest.importorskip("PIL")
from PIL import Image  # noqa: E402

GRID = np.array([[0, 0, 0, 0, 0], [0, 1, 1, 0, 0], [0, 0, 0, 0, 0]], bool)


@pytest.fixture(scope="module")
def env():
    grid = make_map(GRID, pickups=[(0, 1), (2, 2)], dropoffs=[(0, 4)], name="tiny")
    return Environment(grid, EnvConfig(num_agents=3, task="mapd", max_steps=16), distances=False)


def scene(env):
    """Agent 0 IDLE at (2, 4); agent 1 PICKING at (0, 0) -> (0, 1); agent 2 DROPPING at (2, 0) -> (0, 4)."""
    cell_goal = np.asarray(env.params.cell_goal)
    return env.reset(jax.random.key(0)).replace(
        positions=jnp.asarray([[2, 4], [0, 0], [2, 0]], jnp.int32),
        goals=jnp.asarray([-1, cell_goal[0, 1], cell_goal[0, 4]], jnp.int32),
        phases=jnp.asarray([IDLE, PICKING, DROPPING], jnp.int32),
        time=jnp.int32(7),
    )


def episode(env, steps=4):
    state = env.reset(jax.random.key(1))
    states = [state]
    for t in range(steps):
        state, *_ = env.step(jax.random.key(t), state, jnp.asarray([2, 4, 1]))
        states.append(state)
    return states


def test_text_known_answer(env):
    assert render.render_text(env, scene(env)) == "\n".join([
        "t=7  agents=3 (idle 1, picking 1, dropping 1)",
        "Pp..d",
        ".##..",
        "D...I",
        render.LEGEND,
        "agent 0: (2, 4) IDLE, no goal",
        "agent 1: (0, 0) PICKING, goal (0, 1)",
        "agent 2: (2, 0) DROPPING, goal (0, 4)",
    ])
    shared = scene(env).replace(goals=scene(env).goals.at[2].set(scene(env).goals[1]))
    assert render.render_text(env.params, shared, agent_list=False).split("\n")[1] == "P*..."


def test_png_of_a_tiny_episode(env, tmp_path):
    path = tmp_path / "ep.png"
    states = episode(env) + [scene(env)]
    assert render.save_png(env, states, str(path), cell=10) == str(path)
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == (5 * 10, 3 * 10)
        rgb = im.convert("RGB")
        for (r, c), phase in (((2, 4), IDLE), ((0, 0), PICKING), ((2, 0), DROPPING)):
            assert rgb.getpixel((c * 10 + 5, r * 10 + 5)) == render.PHASE_COLOURS[phase]
        assert rgb.getpixel((1 * 10 + 5, 1 * 10 + 5)) == render.OBSTACLE_COLOUR
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".tmp")]


def test_gif_has_one_frame_per_state(env, tmp_path):
    path = tmp_path / "ep.gif"
    states = episode(env, steps=5)
    render.save_gif(env, states, str(path), cell=6, fps=10)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 6
        assert im.size[0] == 5 * 6 and im.size[1] > 3 * 6  # the map plus the progress strip
    # A stacked trajectory (what lax.scan returns) gives the same frames.
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
    assert len(render.trajectory_states(stacked)) == 6


def test_frame_outlines_the_fov_and_rejects_a_bad_one(env):
    image = render.render_frame(env, scene(env), cell=10, fov=3, viewer=1)
    assert image.getpixel((0 + 10 * 2 - 1, 5)) == render.FOV_COLOUR  # right edge of agent 1's 3x3 view
    with pytest.raises(InputError, match="fov"):
        render.render_frame(env, scene(env), fov=4)


def test_atomic_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "keep.png"
    path.write_bytes(b"old")

    def broken(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        render.atomic_save(str(path), broken)
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["keep.png"]
    with pytest.raises(InputError, match="does not exist"):
        render.atomic_save(str(tmp_path / "no" / "x.png"), lambda f: None)


def test_missing_pillow_is_one_clear_error(env, monkeypatch):
    monkeypatch.setitem(sys.modules, "PIL", None)
    with pytest.raises(InputError, match="pip install pillow"):
        render.render_frame(env, scene(env))


def test_render_observation_panel():
    obs = np.zeros((13, 5, 5), np.float32)
    obs[10, 0, 0] = -1.0
    image = render.render_observation(obs, cell=4, gap=2)
    assert image.size == (13 * 5 * 4 + 12 * 2, 5 * 4)


# ---------------------------------------------------------------------------- the CLI
@pytest.mark.parametrize(
    "argv, fragments",
    [
        (["--out", "{tmp}/x.jpg"], ("--out", "x.jpg", ".jpg", ".gif or .png")),
        (["--out", "{tmp}/x"], ("--out", "unknown image type none")),
        (["--out", "{tmp}/missing/x.gif"], ("--out", "does not exist")),
        (["--out", "{tmp}/x.gif", "--fov", "4"], ("--fov", "odd", "4")),
        (["--out", "{tmp}/x.gif", "--steps", "0"], ("--steps", "1..1000", "got 0")),
        (["--out", "{tmp}/x.gif", "--steps", "1001"], ("--steps", "1..1000")),
        (["--out", "{tmp}/x.gif", "--fov", "257"], ("--fov", "3..255")),
        (["--out", "{tmp}/x.gif", "--cell", "0"], ("--cell", "1..64")),
        (["--out", "{tmp}/x.gif", "--cell", "64"], ("--cell 64", "at most 4096")),
        (["--out", "{tmp}/x.gif", "--trail", "-1"], ("--trail", "0..1000")),
        (["--out", "{tmp}/x.gif", "--fps", "nan"], ("--fps", "0 < FPS <= 100")),
        (["--out", "{tmp}/x.gif", "--seed", "-3"], ("--seed", "0..4294967295")),
        (["--out", "{tmp}/x.gif", "--map", "{tmp}/nope.map"], ("nope.map", "no such file")),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(capsys, tmp_path, argv, fragments):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    status, _, err = run_cli(capsys, "render", *argv)
    assert_one_line_error(status, err, *fragments)


def test_cli_writes_a_gif_and_a_png(capsys, tmp_path):
    (tmp_path / "room.txt").write_text(".....\n.#.#.\n.....\n")
    gif = tmp_path / "roll.gif"
    status, out, err = run_cli(capsys, "render", "--map", str(tmp_path / "room.txt"), "--agents", "3", "--steps", "4",
                               "--task", "lmapf", "--out", str(gif), "--fov", "3", "--cell", "8")
    assert status == 0, err
    assert "wrote" in out and str(gif) in out
    with Image.open(gif) as im:
        assert im.n_frames == 5 and im.size[0] == 5 * 8
    png = tmp_path / "roll.png"
    status, out, err = run_cli(capsys, "render", "--map", str(tmp_path / "room.txt"), "--agents", "3", "--steps", "4",
                               "--task", "lmapf", "--policy", "expert", "--out", str(png), "--cell", "8")
    assert status == 0, err
    with Image.open(png) as im:
        assert im.size == (5 * 8, 3 * 8)
