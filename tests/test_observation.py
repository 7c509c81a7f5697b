"""The observation of NUM_CHANNELS planes (SPEC §3.6): known answers per channel on hand-built maps, a
per-agent numpy reference of the documented rules on random states, and jit/vmap behaviour."""

from __future__ import annotations

import functools
import chex
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from env.analysis import find_corridors
from env.environment import Environment
from env.errors import InputError
from env.maps import make_map, parse_pogema_string
from env.observation import (
    CHANNEL_NAMES,
    NUM_CHANNELS,
    check_fov,
    make_observation_tables,
    observe,
    observe_scalars,
    project_to_view,
)
from env.types import ACTION_DELTAS, DROPPING, IDLE, PICKING, EnvConfig

# Two 3x3 rooms joined by a single-file corridor of 11 cells (row 1, columns 3..13). The
# corridor's endpoints are the junctions (1, 2) and (1, 14); its length is 13.
CORRIDOR_H = """
...###########...
.................
...###########...
"""
CORRIDOR_V = "\n".join("".join(r) for r in zip(*[row for row in CORRIDOR_H.strip().split("\n")]))


# ---------------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=None)
def make_env(text_or_map, n, task="lmapf"):
    grid = parse_pogema_string(text_or_map) if isinstance(text_or_map, str) else text_or_map
    return Environment(grid, EnvConfig(num_agents=n, task=task, max_steps=64))


@functools.lru_cache(maxsize=None)
def tables_of(env):
    return make_observation_tables(env)


def place(env, positions, goals, phases=None):
    """A state with agents at ``positions`` heading to goal *cells* ``goals`` (None: IDLE)."""
    state = env.reset(jax.random.key(0))
    cell_goal = np.asarray(env.params.cell_goal)
    ids = [-1 if g is None else int(cell_goal[g[0], g[1]]) for g in goals]
    assert all(i >= 0 or g is None for i, g in zip(ids, goals)), "goal is not in the goal set"
    if phases is None:
        phases = [IDLE if g is None else DROPPING for g in goals]
    return state.replace(
        positions=jnp.asarray(positions, jnp.int32),
        goals=jnp.asarray(ids, jnp.int32),
        phases=jnp.asarray(phases, jnp.int32),
    )


def obs_of(env, state, fov=5, dtype=jnp.float32):
    return np.asarray(observe(env.params, state, tables_of(env), fov=fov, dtype=dtype), np.float32)


def plane(rows):
    """A view plane from rows of characters: '.' 0, '1' 1, 'h' 0.5."""
    return np.array([[{".": 0.0, "1": 1.0, "h": 0.5}[c] for c in r] for r in rows], np.float32)


# ---------------------------------------------------------------------------- numpy reference
def reference(env, state, fov):
    """Per-agent loops over the documented rules (docstring of env.observation.observe)."""
    m, half = fov, fov // 2
    obst = np.asarray(env.params.obstacles)
    h, w = obst.shape
    dist = np.asarray(env.params.distances)
    goal_cells = np.asarray(env.params.goal_cells)
    pos = np.asarray(state.positions)
    goals = np.asarray(state.goals)
    phases = np.asarray(state.phases)
    n = len(pos)
    corr = find_corridors(~obst)
    chains = [[tuple(c) for c in corr.chain(k)] for k in range(corr.num_corridors)]
    cid = corr.cell_corridor

    def d(i, cell):
        r, c = cell
        if goals[i] < 0 or not (0 <= r < h and 0 <= c < w):
            return 2**30
        return dist[goals[i], r, c]

    def path(i, steps):  # shortest path, ties to the lowest action index; stays on arrival
        cells, cur = [], tuple(pos[i])
        for _ in range(steps):
            here = d(i, cur)
            best = None
            for a in range(1, 5):
                nxt = (cur[0] + ACTION_DELTAS[a][0], cur[1] + ACTION_DELTAS[a][1])
                if d(i, nxt) < here and (best is None or d(i, nxt) < d(i, best)):
                    best = nxt
            cur = best if best is not None else cur
            cells.append(cur)
        return cells

    def move_dir(u, v):
        """(corridor, direction) of a move u -> v, or None when it touches no corridor."""
        cu = cid[u] if 0 <= u[0] < h and 0 <= u[1] < w else -1
        cv = cid[v] if 0 <= v[0] < h and 0 <= v[1] < w else -1
        k = cu if cu >= 0 else cv
        if k < 0:
            return None
        if u == v:
            return k, 0
        ch = chains[k]
        iu = [i for i, c in enumerate(ch) if c == u]
        iv = [i for i, c in enumerate(ch) if c == v]
        for a in iu:  # the pair of chain indices that are neighbours along the chain
            for b in iv:
                if abs(a - b) == 1:
                    return k, int(np.sign(b - a))
        raise AssertionError("move along no corridor")

    horizon = max(half, 3)
    paths = [path(i, horizon) for i in range(n)]
    heading = {}
    for j in range(n):
        k = cid[tuple(pos[j])]
        if k >= 0:
            heading[j] = (k, move_dir(tuple(pos[j]), paths[j][0])[1])
    deltas = np.zeros((corr.num_corridors, 2), np.float32)
    for k in range(corr.num_corridors):
        deltas[k] = (corr.endpoints[k, 1] - corr.endpoints[k, 0]) / (corr.lengths[k] - 1)

    out = np.zeros((n, NUM_CHANNELS, m, m), np.float32)
    for i in range(n):
        r0, c0 = pos[i]
        through = {}
        prev = tuple(pos[i])
        for cell in paths[i][:half]:
            md = move_dir(prev, cell)
            if md is not None and md[1] != 0:
                through.setdefault(md[0], md[1])
            prev = cell
        for a in range(m):
            for b in range(m):
                r, c = r0 - half + a, c0 - half + b
                inside = 0 <= r < h and 0 <= c < w
                out[i, 0, a, b] = 1.0 if not inside or obst[r, c] else 0.0
                out[i, 2, a, b] = phases[i] / 2
                for j in range(n):
                    if j == i:
                        continue
                    if tuple(pos[j]) == (r, c):
                        out[i, 3, a, b] = 1.0
                        out[i, 5, a, b] = phases[j] / 2
                    if goals[j] >= 0 and tuple(goal_cells[goals[j]]) == (r, c):
                        out[i, 4, a, b] = 1.0
                    for k in range(3):
                        if paths[j][k] == (r, c):
                            out[i, 7 + k, a, b] = 1.0
                if (r, c) in paths[i][:half]:
                    out[i, 6, a, b] = 1.0
                if inside and cid[r, c] >= 0:
                    k = cid[r, c]
                    out[i, 10:12, a, b] = deltas[k]
                    others = [heading[j][1] for j in heading if j != i and heading[j][0] == k]
                    dk = through.get(k, 0)
                    out[i, 12, a, b] = float(any(x in (-dk, 0) for x in others) if dk else bool(others))
        if goals[i] >= 0:
            dr, dc = goal_cells[goals[i]] - pos[i]
            big = max(abs(dr), abs(dc))
            if big > half:  # round half away from zero
                dr = int(np.sign(dr) * np.floor(abs(dr) * half / big + 0.5))
                dc = int(np.sign(dc) * np.floor(abs(dc) * half / big + 0.5))
            out[i, 1, dr + half, dc + half] = 1.0
    return out


def random_state(env, seed, phases_random=False):
    state = env.reset(jax.random.key(seed))
    rng = np.random.default_rng(seed)
    n = env.num_agents
    g = env.params.goal_cells.shape[0]
    goals = rng.integers(0, g, n)
    phases = np.full(n, DROPPING)
    if phases_random:
        phases = rng.integers(0, 3, n)
        goals = np.where(phases == IDLE, -1, goals)
    return state.replace(goals=jnp.asarray(goals, jnp.int32), phases=jnp.asarray(phases, jnp.int32))


# ---------------------------------------------------------------------------- known answers
OPEN_21 = make_map(np.zeros((21, 21), bool), name="open21")
OPEN_7 = make_map(np.zeros((7, 7), bool), name="open7")


def test_channel_names_and_fov_checks():
    assert len(CHANNEL_NAMES) == NUM_CHANNELS == 13
    assert check_fov(11) == 11 and check_fov(3) == 3
    for bad in (4, 1, 0, -3, 2, 10.0, True, "11"):
        with pytest.raises(InputError, match="fov"):
            check_fov(bad)
    env = make_env(CORRIDOR_H, 2)
    with pytest.raises(InputError, match="fov"):
        observe(env.params, env.reset(jax.random.key(0)), make_observation_tables(env), fov=6)
    with pytest.raises(InputError, match="dtype"):
        observe(env.params, env.reset(jax.random.key(0)), make_observation_tables(env), fov=5, dtype=jnp.int32)


@pytest.mark.parametrize(
    "goal, cell",
    [
        ((0, 10), (0, 2)),  # north: top centre
        ((20, 10), (4, 2)),  # south: bottom centre
        ((10, 20), (2, 4)),  # east: right centre
        ((10, 0), (2, 0)),  # west: left centre
        ((2, 18), (0, 4)),  # north-east diagonal: top-right corner
        ((18, 2), (4, 0)),  # south-west diagonal: bottom-left corner
        ((20, 20), (4, 4)),  # south-east diagonal
        ((0, 15), (0, 3)),  # offset (-10, 5): column 5 * 2 / 10 = 1
        ((2, 12), (0, 3)),  # offset (-8, 2): 0.5 rounds away from zero, to 1
        ((2, 8), (0, 1)),  # offset (-8, -2): -0.5 rounds to -1 (the mirror image)
        ((11, 9), (3, 1)),  # inside the view: the goal itself
        ((10, 10), (2, 2)),  # on the goal: the centre
    ],
)
def test_own_goal_projection(goal, cell):
    env = make_env(OPEN_21, 1)
    obs = obs_of(env, place(env, [(10, 10)], [goal]))
    expected = np.zeros((5, 5), np.float32)
    expected[cell] = 1.0
    np.testing.assert_array_equal(obs[0, 1], expected)


def test_project_to_view_is_on_the_border_ring():
    offs = np.array([[dr, dc] for dr in range(-12, 13) for dc in range(-12, 13)], np.int32)
    p = np.asarray(project_to_view(jnp.asarray(offs), 3))
    big = np.abs(offs).max(axis=1)
    assert (np.abs(p).max(axis=1)[big > 3] == 3).all()
    np.testing.assert_array_equal(p[big <= 3], offs[big <= 3])
    np.testing.assert_array_equal(np.asarray(project_to_view(jnp.asarray(-offs), 3)), -p)  # point symmetric
    np.testing.assert_array_equal(np.asarray(project_to_view(jnp.asarray(offs[:, ::-1]), 3)), p[:, ::-1])  # transpose


def test_idle_agent_has_no_goal_mark():
    env = make_env(OPEN_21, 1)
    obs = obs_of(env, place(env, [(10, 10)], [None], phases=[IDLE]))
    assert obs[0, 1].sum() == 0 and obs[0, 2].sum() == 0
    np.testing.assert_array_equal(obs[0, 6], plane([".....", ".....", "..1..", ".....", "....."]))  # stays


def test_agents_at_corners_and_borders():
    grid = make_map(np.array([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]], bool))
    env = make_env(grid, 3)
    state = place(env, [(0, 0), (2, 3), (0, 3)], [(0, 1), (2, 2), (1, 3)])
    obs = obs_of(env, state)
    # Channel 0: the map and everything outside it as obstacles.
    np.testing.assert_array_equal(obs[0, 0], plane(["11111", "11111", "11...", "11.1.", "11..."]))
    np.testing.assert_array_equal(obs[1, 0], plane(["...11", "1..11", "...11", "11111", "11111"]))
    np.testing.assert_array_equal(obs[2, 0], plane(["11111", "11111", "...11", "1..11", "...11"]))
    # Channel 3: others' positions (agent 0 sees nobody within two cells).
    assert obs[0, 3].sum() == 0
    np.testing.assert_array_equal(obs[1, 3], plane(["..1..", ".....", ".....", ".....", "....."]))
    np.testing.assert_array_equal(obs[2, 3], plane([".....", ".....", ".....", ".....", "..1.."]))
    # Channel 1: goals next to each agent (inside the view).
    np.testing.assert_array_equal(obs[0, 1], plane([".....", ".....", "...1.", ".....", "....."]))
    np.testing.assert_array_equal(obs[2, 1], plane([".....", ".....", ".....", "..1..", "....."]))


def _others_scene(env, share_goal):
    # Viewer 0 at (3, 3) heads to (3, 1); agent 1 at (2, 4) to (0, 4); agent 2 at (5, 1) to (5, 5);
    # agent 3 at (1, 1) heads down to (3, 1) (the viewer's goal) or to (1, 0).
    goal3 = (3, 1) if share_goal else (1, 0)
    return place(env, [(3, 3), (2, 4), (5, 1), (1, 1)], [(3, 1), (0, 4), (5, 5), goal3])


def test_others_goals_paths_and_predictions():
    env = make_env(OPEN_7, 4)
    obs = obs_of(env, _others_scene(env, share_goal=True))[0]
    np.testing.assert_array_equal(obs[1], plane([".....", ".....", "1....", ".....", "....."]))  # own goal
    np.testing.assert_array_equal(obs[2], np.ones((5, 5)))  # lmapf: DROPPING
    np.testing.assert_array_equal(obs[3], plane(["1....", "...1.", ".....", ".....", "1...."]))
    np.testing.assert_array_equal(obs[4], plane([".....", ".....", "1....", ".....", "....1"]))  # 3 shares it
    np.testing.assert_array_equal(obs[5], plane(["1....", "...1.", ".....", ".....", "1...."]))
    np.testing.assert_array_equal(obs[6], plane([".....", ".....", "11...", ".....", "....."]))  # t+1, t+2
    np.testing.assert_array_equal(obs[7], plane(["...1.", "1....", ".....", ".....", ".1..."]))
    np.testing.assert_array_equal(obs[8], plane([".....", ".....", "1....", ".....", "..1.."]))
    np.testing.assert_array_equal(obs[9], plane([".....", ".....", "1....", ".....", "...1."]))
    # Without a sharer the viewer's own goal is not among the others' goals; agent 3 now heads
    # left to (1, 0), outside the view, and stays there.
    obs = obs_of(env, _others_scene(env, share_goal=False))[0]
    np.testing.assert_array_equal(obs[4], plane([".....", ".....", ".....", ".....", "....1"]))
    np.testing.assert_array_equal(obs[7], plane(["...1.", ".....", ".....", ".....", ".1..."]))


def test_working_states_mapd():
    grid = make_map(np.zeros((5, 5), bool), pickups=[(0, 0), (4, 4)], dropoffs=[(0, 4)])
    env = make_env(grid, 3, task="mapd")
    state = place(env, [(2, 2), (1, 2), (3, 3)], [None, (0, 0), (0, 4)], phases=[IDLE, PICKING, DROPPING])
    obs = obs_of(env, state, fov=3)
    np.testing.assert_array_equal(obs[0, 2], np.zeros((3, 3)))
    np.testing.assert_array_equal(obs[1, 2], np.full((3, 3), 0.5))
    np.testing.assert_array_equal(obs[2, 2], np.ones((3, 3)))
    np.testing.assert_array_equal(obs[0, 5], plane([".h.", "...", "..1"]))
    np.testing.assert_array_equal(obs[0, 3], plane([".1.", "...", "..1"]))
    # Agent 1 at (1, 2) sees the IDLE agent 0 below it: a position, and a working state of 0.
    np.testing.assert_array_equal(obs[1, 3], plane(["...", "...", ".1."]))
    np.testing.assert_array_equal(obs[1, 5], np.zeros((3, 3)))


# ---- corridors: both orientations, an agent heading each way
def _corridor_obs(text, viewer, viewer_goal, other, other_goal, fov=5, transpose=False):
    t = (lambda c: (c[1], c[0])) if transpose else (lambda c: c)
    env = make_env(text, 2)
    state = place(env, [t(viewer), t(other)], [t(viewer_goal), t(other_goal)])
    obs = obs_of(env, state, fov=fov)[0]
    return obs.transpose(0, 2, 1) if transpose else obs


@pytest.mark.parametrize("transpose", [False, True], ids=["horizontal", "vertical"])
def test_corridor_channels(transpose):
    text = CORRIDOR_V if transpose else CORRIDOR_H
    corridor_row = plane([".....", ".....", "11111", ".....", "....."])
    # The viewer in the corridor heads east (towards endpoint 1, direction +1).
    obs = _corridor_obs(text, (1, 6), (1, 16), (1, 9), (1, 0), transpose=transpose)
    np.testing.assert_array_equal(obs[0], plane(["11111", "11111", ".....", "11111", "11111"]))
    # Endpoints (1, 2) and (1, 14): delta (0, 12) / 12 for the horizontal corridor, (12, 0) / 12
    # for the vertical one (viewed transposed back here, so it shows up in the other channel).
    np.testing.assert_array_equal(obs[11 if not transpose else 10], corridor_row)
    np.testing.assert_array_equal(obs[10 if not transpose else 11], np.zeros((5, 5)))
    # Another agent inside heads west, against the viewer: blocked along the whole corridor.
    np.testing.assert_array_equal(obs[12], corridor_row)
    # ... heading east, the same way: not blocked.
    obs = _corridor_obs(text, (1, 6), (1, 16), (1, 9), (1, 16), transpose=transpose)
    np.testing.assert_array_equal(obs[12], np.zeros((5, 5)))
    # ... staying inside (on its goal): blocked.
    obs = _corridor_obs(text, (1, 6), (1, 16), (1, 9), (1, 9), transpose=transpose)
    np.testing.assert_array_equal(obs[12], corridor_row)
    # ... heading west beyond the view (column 12): still blocked, the corridor is one unit.
    obs = _corridor_obs(text, (1, 6), (1, 16), (1, 12), (1, 0), transpose=transpose)
    np.testing.assert_array_equal(obs[12], corridor_row)
    # The viewer heads west and the other east: blocked; both west: not.
    obs = _corridor_obs(text, (1, 9), (1, 0), (1, 5), (1, 16), transpose=transpose)
    np.testing.assert_array_equal(obs[12], corridor_row)
    obs = _corridor_obs(text, (1, 9), (1, 0), (1, 5), (1, 0), transpose=transpose)
    np.testing.assert_array_equal(obs[12], np.zeros((5, 5)))
    # The other agent outside the corridor, in the east room: not blocked.
    obs = _corridor_obs(text, (1, 6), (1, 16), (0, 15), (2, 16), transpose=transpose)
    np.testing.assert_array_equal(obs[12], np.zeros((5, 5)))


def test_corridor_not_on_the_path_is_blocked_when_occupied():
    # The viewer in the west room heads to (0, 0): its path does not use the long corridor,
    # whose first cell (1, 3) is at view (2, 4). Room corners are one-cell L-shaped corridors:
    # (0, 0) between (0, 1) and (1, 0): delta ((1, 0) - (0, 1)) / 2 = (0.5, -0.5); (0, 2) between
    # (0, 1) and (1, 2): (0.5, 0.5); likewise (2, 0): (0.5, 0.5) and (2, 2): (0.5, -0.5).
    obs = _corridor_obs(CORRIDOR_H, (1, 1), (0, 0), (1, 10), (1, 0))
    np.testing.assert_array_equal(obs[12], plane([".....", ".....", "....1", ".....", "....."]))
    np.testing.assert_array_equal(obs[10], plane([".....", ".h.h.", ".....", ".h.h.", "....."]))
    np.testing.assert_array_equal(obs[11], -plane([".....", ".h...", ".....", "...h.", "....."])
                                  + plane([".....", "...h.", "....1", ".h...", "....."]))
    obs = _corridor_obs(CORRIDOR_H, (1, 1), (0, 0), (0, 16), (1, 0))  # the other in the east room
    np.testing.assert_array_equal(obs[12], np.zeros((5, 5)))


# ---------------------------------------------------------------------------- the reference
WAREHOUSE = """
..........
.###.####.
..........
.###.####.
..........
"""


@functools.lru_cache(maxsize=None)
def warehouse_env(n, task):
    grid = parse_pogema_string(WAREHOUSE)
    shelves = grid.obstacles
    near = np.zeros_like(shelves)
    near[:-1] |= shelves[1:]
    near[1:] |= shelves[:-1]
    pickups = np.argwhere(near & ~shelves)
    grid = make_map(shelves, pickups=pickups, dropoffs=[(0, 0), (4, 9), (2, 9)], name="wh")
    return Environment(grid, EnvConfig(num_agents=n, task=task, max_steps=64))


@pytest.mark.parametrize(
    "case",
    [
        ("wh mapd", lambda: warehouse_env(9, "mapd"), True, (3, 7)),
        ("wh lmapf", lambda: warehouse_env(12, "lmapf"), False, (5,)),
        ("corridor h", lambda: make_env(CORRIDOR_H, 8), False, (5,)),
        ("corridor v", lambda: make_env(CORRIDOR_V, 8), False, (5,)),
    ],
    ids=lambda c: c[0],
)
def test_matches_numpy_reference(case):
    _, build, random_phases, fovs = case
    env = build()
    tables = make_observation_tables(env)
    for seed in range(3):
        state = random_state(env, seed, random_phases)
        for fov in fovs:
            got = np.asarray(observe(env.params, state, tables, fov=fov, dtype=jnp.float32))
            want = reference(env, state, fov)
            for ch in range(NUM_CHANNELS):
                np.testing.assert_allclose(got[:, ch], want[:, ch], atol=1e-6, err_msg=f"seed {seed} fov {fov} channel {ch} {CHANNEL_NAMES[ch]}")


def test_rollout_states_match_reference():
    """States reached by the dynamics (agents in corridors, on goals, just assigned)."""
    env = warehouse_env(8, "mapd")
    tables = make_observation_tables(env)
    state = env.reset(jax.random.key(3))
    step = jax.jit(env.step)
    key = jax.random.key(4)
    for t in range(12):
        key, k_a, k_s = jax.random.split(key, 3)
        state, *_ = step(k_s, state, jax.random.randint(k_a, (8,), 0, 5))
        if t % 4 == 3:
            got = np.asarray(observe(env.params, state, tables, fov=5, dtype=jnp.float32))
            np.testing.assert_allclose(got, reference(env, state, 5), atol=1e-6)


# ---------------------------------------------------------------------------- properties
_CROP_ENV = Environment(make_map(np.zeros((6, 7), bool)), EnvConfig(num_agents=2, task="lmapf"))


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_channel_0_is_the_padded_map_crop(data):
    h, w = 6, 7
    blocked = np.array(data.draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w)), bool).reshape(h, w)
    blocked[0, :2] = False  # at least two free cells
    free = np.argwhere(~blocked)
    fov = data.draw(st.sampled_from([3, 5, 7]))
    picks = data.draw(st.lists(st.integers(0, len(free) - 1), min_size=2, max_size=2, unique=True))
    # One compilation for all examples: the obstacles of one shape swapped into fixed params,
    # IDLE agents (no path, so the distance tables do not matter) and tables padded to a fixed
    # corridor count (a 6x7 map has fewer than 42 corridors).
    params = _CROP_ENV.params.replace(obstacles=jnp.asarray(blocked))
    state = _CROP_ENV.reset(jax.random.key(0)).replace(
        positions=jnp.asarray(free[picks], jnp.int32), goals=jnp.full((2,), -1, jnp.int32), phases=jnp.zeros((2,), jnp.int32)
    )
    tables = make_observation_tables(blocked, num_corridors=h * w)
    obs = np.asarray(observe(params, state, tables, fov=fov, dtype=jnp.float32))
    half = fov // 2
    padded = np.pad(blocked, half, constant_values=True)
    for i, (r, c) in enumerate(free[picks]):
        np.testing.assert_array_equal(obs[i, 0], padded[r : r + fov, c : c + fov])


def test_padded_tables_give_the_same_observation():
    env = warehouse_env(9, "mapd")
    state = random_state(env, 1, True)
    tables = make_observation_tables(env)
    padded = make_observation_tables(env.grid_map, num_corridors=tables.num_corridors + 5)
    assert padded.num_corridors == tables.num_corridors + 5
    np.testing.assert_array_equal(
        np.asarray(observe(env.params, state, tables, fov=7), np.float32),
        np.asarray(observe(env.params, state, padded, fov=7), np.float32),
    )
    with pytest.raises(InputError, match="num_corridors"):
        make_observation_tables(env, num_corridors=tables.num_corridors - 1)


@pytest.mark.parametrize("task", ["mapf", "lmapf", "mapd"])
def test_shape_and_dtype_stable_across_tasks(task):
    env = warehouse_env(6, task)
    tables = make_observation_tables(env)
    state = env.reset(jax.random.key(1))
    obs = observe(env.params, state, tables)  # the defaults: 11 x 11, bfloat16
    assert obs.shape == (6, 13, 11, 11) and obs.dtype == jnp.bfloat16
    assert float(jnp.min(obs)) >= -1 and float(jnp.max(obs)) <= 1
    if task != "mapd":
        assert bool(jnp.all(obs[:, 2] == 1))  # DROPPING throughout


def test_bfloat16_is_float32_rounded():
    env = warehouse_env(9, "mapd")
    tables = make_observation_tables(env)
    state = random_state(env, 0, True)
    f32 = observe(env.params, state, tables, fov=7, dtype=jnp.float32)
    bf16 = observe(env.params, state, tables, fov=7)
    assert bf16.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(bf16.astype(jnp.float32)), np.asarray(f32.astype(jnp.bfloat16).astype(jnp.float32)))


def test_jit_compiles_once_and_vmaps():
    env = warehouse_env(6, "mapd")
    tables = make_observation_tables(env)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def batched(params, states, tables):
        return jax.vmap(observe, in_axes=(None, 0, None))(params, states, tables)

    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.vmap(env.reset, in_axes=(0, None))(keys, env.params)
    out = batched(env.params, states, tables)
    for k in range(3):  # new states, same shapes: no retrace
        states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(k + 1), 3), env.params)
        out = batched(env.params, states, tables)
    assert out.shape == (3, 6, 13, 11, 11)
    one = jax.tree.map(lambda x: x[1], states)
    np.testing.assert_array_equal(np.asarray(out[1], np.float32), np.asarray(observe(env.params, one, tables), np.float32))
    chex.clear_trace_counter()


def test_observe_scalars():
    env = make_env(OPEN_7, 2)
    state = place(env, [(3, 3), (0, 0)], [(0, 1), (0, 0)])
    s = np.asarray(observe_scalars(env.params, state))
    np.testing.assert_allclose(s[0], [-3 / 7, -2 / 7, 5 / 7, 1.0], rtol=1e-6)
    np.testing.assert_allclose(s[1], [0, 0, 0, 1.0])
