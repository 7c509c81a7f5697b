"""Rendering of states and trajectories: text, PNG pictures and GIF animations (SPEC §3.7).

::

    print(render_text(env, state))
    save_gif(env, states, "run.gif")          # states: a list of EnvState, or one [T, ...] EnvState

Everything runs on the host, outside jit: device arrays are read once with ``numpy.asarray``
and drawn with numpy and pillow. Pillow is imported inside the image functions (without it they
raise :class:`env.errors.InputError` saying how to get it). A *trajectory* is a sequence of
:class:`env.types.EnvState` or one ``EnvState`` with a leading time axis ``[T, ...]``.

Colours (text glyphs): obstacle dark grey (``#``); free cell near white, pickup pale yellow,
drop-off pale green (``.``); agents by working state: IDLE grey (``I``), PICKING orange (``P``),
DROPPING blue (``D``; every ``mapf``/``lmapf`` agent); goals as diamond outlines (``p`` / ``d``
by the owner's state, ``*`` several owners); trails as small squares.
"""

from __future__ import annotations

import os
import tempfile
from typing import Optional

import numpy as np

from env.errors import InputError
from env.types import DROPPING, IDLE, PICKING, EnvParams, EnvState

PHASE_NAMES = {IDLE: "IDLE", PICKING: "PICKING", DROPPING: "DROPPING"}
PHASE_GLYPHS = {IDLE: "I", PICKING: "P", DROPPING: "D"}
GOAL_GLYPHS = {IDLE: "?", PICKING: "p", DROPPING: "d"}

PHASE_COLOURS = {IDLE: (140, 140, 140), PICKING: (235, 130, 20), DROPPING: (30, 100, 220)}
OBSTACLE_COLOUR = (55, 55, 60)
FREE_COLOUR = (246, 246, 244)
PICKUP_COLOUR = (250, 238, 190)
DROPOFF_COLOUR = (200, 240, 200)
FOV_COLOUR = (220, 30, 60)

LEGEND = (
    "legend: # obstacle  . free  I/P/D agent idle/picking/dropping  "
    "p/d goal of a picking/dropping agent  * goal of several agents"
)


# ---------------------------------------------------------------------------- host views
def _params_of(env_or_params) -> EnvParams:
    params = getattr(env_or_params, "params", env_or_params)
    if not hasattr(params, "obstacles"):
        raise TypeError(f"expected an Environment or EnvParams, got {type(env_or_params).__name__}")
    return params


class _HostMap:
    """The map constants the renderers need, as numpy (read once per call)."""

    def __init__(self, env_or_params):
        params = _params_of(env_or_params)
        self.obstacles = np.asarray(params.obstacles, bool)
        self.goal_cells = np.asarray(params.goal_cells).reshape(-1, 2)
        self.pickups = self.goal_cells[np.asarray(params.pickup_ids, np.int64)] if params.pickup_ids.size else np.zeros((0, 2), int)
        self.dropoffs = self.goal_cells[np.asarray(params.dropoff_ids, np.int64)] if params.dropoff_ids.size else np.zeros((0, 2), int)
        self.height, self.width = self.obstacles.shape


class _HostState:
    """One state's agents as numpy: positions ``[N, 2]``, goal cells ``[N, 2]`` (-1 when
    IDLE), phases ``[N]``, time."""

    def __init__(self, hmap: _HostMap, state: EnvState):
        self.positions = np.asarray(state.positions).reshape(-1, 2)
        goals = np.asarray(state.goals).reshape(-1)
        if self.positions.shape[0] != goals.shape[0]:
            raise ValueError("render: pass one state, not a batch or a trajectory (see trajectory_states)")
        self.has_goal = goals >= 0
        self.goal_cells = np.where(self.has_goal[:, None], hmap.goal_cells[np.maximum(goals, 0)], -1)
        self.phases = np.asarray(state.phases).reshape(-1)
        self.time = int(np.asarray(state.time))


def trajectory_states(trajectory) -> list:
    """Splits a trajectory into a list of single states.

    Args:
      trajectory: a sequence of :class:`EnvState`, or one ``EnvState`` with a leading time
        axis ``[T, ...]`` on every leaf, or a single state (a one-step trajectory).
    Returns:
      ``list`` of ``EnvState`` with numpy leaves.
    """
    if isinstance(trajectory, EnvState):
        positions = np.asarray(trajectory.positions)
        if positions.ndim == 2:
            return [trajectory]
        if positions.ndim != 3:
            raise ValueError(f"render: a stacked trajectory has positions [T, N, 2], got shape {positions.shape}")
        leaves = {f: np.asarray(getattr(trajectory, f)) for f in ("positions", "goals", "phases", "time")}
        return [trajectory.replace(**{f: v[t] for f, v in leaves.items()}) for t in range(positions.shape[0])]
    states = list(trajectory)
    if not states:
        raise ValueError("render: the trajectory is empty")
    return states


# ---------------------------------------------------------------------------- text
def render_text(env_or_params, state: EnvState, *, agent_list: Optional[bool] = None) -> str:
    """A text picture of one state: a header, the map with agents and goals, a legend.

    Args:
      env_or_params: an :class:`env.environment.Environment` or its :class:`EnvParams`.
      state: one environment's :class:`EnvState`.
      agent_list: also list every agent (position, phase, goal); default: when N <= 16.
    Returns:
      ``str``: ``t=...`` header line, H rows of W glyphs (see the module docstring; an agent hides
      a goal under it), the legend line, then the agent list if any. No trailing newline.
    """
    hmap = _HostMap(env_or_params)
    s = _HostState(hmap, state)
    grid = np.where(hmap.obstacles, "#", ".").astype("<U1")
    owners: dict = {}
    for i in np.flatnonzero(s.has_goal):
        owners.setdefault(tuple(s.goal_cells[i]), []).append(int(s.phases[i]))
    for (r, c), phases in owners.items():
        grid[r, c] = "*" if len(phases) > 1 else GOAL_GLYPHS[phases[0]]
    for (r, c), ph in zip(s.positions, s.phases):
        grid[r, c] = PHASE_GLYPHS[int(ph)]
    counts = {ph: int(np.sum(s.phases == ph)) for ph in (IDLE, PICKING, DROPPING)}
    header = (f"t={s.time}  agents={len(s.phases)} (idle {counts[IDLE]}, picking {counts[PICKING]}, "
              f"dropping {counts[DROPPING]})")
    lines = [header, *("".join(row) for row in grid), LEGEND]
    if agent_list is None:
        agent_list = len(s.phases) <= 16
    if agent_list:
        for i, ((r, c), ph) in enumerate(zip(s.positions, s.phases)):
            goal = f"goal ({s.goal_cells[i, 0]}, {s.goal_cells[i, 1]})" if s.has_goal[i] else "no goal"
            lines.append(f"agent {i}: ({r}, {c}) {PHASE_NAMES[int(ph)]}, {goal}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- images
def _pil():
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise InputError("image rendering needs pillow: pip install pillow (or pip install 'separ-jax[plot]')") from None
    return Image, ImageDraw


def auto_cell_size(height: int, width: int, target: int = 800) -> int:
    """Pixels per cell so that the longer side is about ``target`` pixels (2..24)."""
    return int(np.clip(target // max(height, width, 1), 2, 24))


def _lighter(colour, amount=0.55):
    return tuple(int(round(c + (255 - c) * amount)) for c in colour)


def render_frame(
    env_or_params,
    state: EnvState,
    *,
    cell: Optional[int] = None,
    trail: Optional[np.ndarray] = None,
    fov: Optional[int] = None,
    viewer: int = 0,
):
    """A picture of one state.

    Args:
      env_or_params: an :class:`env.environment.Environment` or its :class:`EnvParams`.
      state: one environment's :class:`EnvState`.
      cell: pixels per cell (default :func:`auto_cell_size`).
      trail: ``[K, N, 2]`` earlier positions (oldest first), drawn as small squares in a light
        tint of each agent's current phase colour.
      fov: outline the ``fov × fov`` view of agent ``viewer`` (odd, >= 3).
      viewer: the agent whose view is outlined.
    Returns:
      ``PIL.Image.Image``, RGB, ``W * cell`` wide and ``H * cell`` high. The centre pixel of
      an agent's cell has its phase colour (:data:`PHASE_COLOURS`).
    Raises:
      InputError: pillow is not installed; ``fov`` even or below 3.
    """
    Image, ImageDraw = _pil()
    hmap = _HostMap(env_or_params)
    s = _HostState(hmap, state)
    cell = auto_cell_size(hmap.height, hmap.width) if cell is None else int(cell)
    if cell < 1:
        raise InputError(f"cell: must be a positive number of pixels, got {cell}")

    # The background per cell, then scaled up by whole pixels (vectorised, no per-cell drawing).
    rgb = np.empty((hmap.height, hmap.width, 3), np.uint8)
    rgb[:] = FREE_COLOUR
    for cells, colour in ((hmap.pickups, PICKUP_COLOUR), (hmap.dropoffs, DROPOFF_COLOUR)):
        if len(cells):
            rgb[cells[:, 0], cells[:, 1]] = colour
    rgb[hmap.obstacles] = OBSTACLE_COLOUR
    image = Image.fromarray(np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1), "RGB")
    draw = ImageDraw.Draw(image)

    def box(r, c, inset):
        x0, y0 = c * cell + inset, r * cell + inset
        return [x0, y0, x0 + cell - 1 - 2 * inset, y0 + cell - 1 - 2 * inset]

    if trail is not None and len(trail) and cell >= 3:
        trail = np.asarray(trail).reshape(-1, len(s.phases), 2)
        inset = max(1, cell * 3 // 8)
        for k in range(trail.shape[0]):
            for i, (r, c) in enumerate(trail[k]):
                draw.rectangle(box(r, c, inset), fill=_lighter(PHASE_COLOURS[int(s.phases[i])]))
    for i in np.flatnonzero(s.has_goal):
        r, c = s.goal_cells[i]
        colour = PHASE_COLOURS[int(s.phases[i])]
        if cell >= 5:  # a diamond outline
            x0, y0, x1, y1 = box(r, c, 1)
            xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
            draw.polygon([(xm, y0), (x1, ym), (xm, y1), (x0, ym)], outline=colour, width=max(1, cell // 8))
        else:
            draw.rectangle(box(r, c, 0), outline=colour)
    for (r, c), ph in zip(s.positions, s.phases):
        colour = PHASE_COLOURS[int(ph)]
        if cell >= 5:
            draw.ellipse(box(r, c, max(1, cell // 8)), fill=colour, outline=(20, 20, 20))
        else:
            draw.rectangle(box(r, c, 0), fill=colour)
    if fov is not None:
        from env.observation import check_fov

        half = check_fov(fov) // 2
        if not 0 <= viewer < len(s.phases):
            raise InputError(f"viewer: agent {viewer} does not exist (N = {len(s.phases)})")
        r, c = s.positions[viewer]
        x0, y0 = (c - half) * cell, (r - half) * cell
        side = (2 * half + 1) * cell - 1
        draw.rectangle([x0, y0, x0 + side, y0 + side], outline=FOV_COLOUR, width=max(1, cell // 8))
    return image


def _frames(env_or_params, states, cell, trail_length, fov, viewer):
    positions = np.stack([np.asarray(s.positions) for s in states])  # [T, N, 2]
    frames = []
    for t, state in enumerate(states):
        lo = 0 if trail_length is None else max(0, t - trail_length)
        frames.append(render_frame(env_or_params, state, cell=cell, trail=positions[lo:t], fov=fov, viewer=viewer))
    return frames


def atomic_save(path: str, save) -> str:
    """Writes via ``save(file_object)`` to a temporary file beside ``path``, then renames it
    over ``path`` (``os.replace``), so a reader never sees a half-written image and an error
    leaves any earlier file in place."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"{path}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.splitext(path)[1], dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            save(f)
        # mkstemp makes the file private (0600); give it the mode a plain open() would have.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_png(
    env_or_params,
    trajectory,
    path: str,
    *,
    cell: Optional[int] = None,
    trail_length: Optional[int] = None,
    fov: Optional[int] = None,
    viewer: int = 0,
) -> str:
    """Writes a PNG of a trajectory's last state with the agents' trails, atomically.

    Args:
      env_or_params: the environment or its params; trajectory: see the module docstring (a
        single state gives a picture without trails); path: the ``.png`` file to write.
      cell: pixels per cell; trail_length: steps of trail drawn (default: the whole
        trajectory); fov, viewer: outline agent ``viewer``'s view.
    Returns:
      ``path``.
    """
    states = trajectory_states(trajectory)
    positions = np.stack([np.asarray(s.positions) for s in states])  # [T, N, 2]
    lo = 0 if trail_length is None else max(0, len(states) - 1 - trail_length)
    frame = render_frame(env_or_params, states[-1], cell=cell, trail=positions[lo:-1], fov=fov, viewer=viewer)
    return atomic_save(path, lambda f: frame.save(f, format="PNG"))


def save_gif(
    env_or_params,
    trajectory,
    path: str,
    *,
    cell: Optional[int] = None,
    trail_length: Optional[int] = 8,
    fps: float = 8.0,
    fov: Optional[int] = None,
    viewer: int = 0,
) -> str:
    """Writes an animated GIF, one frame per state of the trajectory, atomically.

    Each frame is :func:`render_frame` of its state (with trails) above a thin progress strip
    (``max(3, H * cell // 60)`` pixels high, its filled length proportional to the step).

    Args:
      env_or_params: the environment or its params; trajectory: see the module docstring;
      path: the ``.gif`` file to write.
      cell: pixels per cell; trail_length: steps of trail behind each agent (None: all);
      fps: frames per second; fov, viewer: outline agent ``viewer``'s view in every frame.
    Returns:
      ``path``.
    """
    if fps <= 0:
        raise InputError(f"fps: must be positive, got {fps}")
    Image, ImageDraw = _pil()
    frames = _frames(env_or_params, trajectory_states(trajectory), cell, trail_length, fov, viewer)
    # A progress strip under the map: it shows the time, and it keeps consecutive frames
    # distinct (pillow merges identical consecutive GIF frames into one longer frame).
    width, height = frames[0].size
    strip = max(3, height // 60)
    total = len(frames)
    out = []
    for t, frame in enumerate(frames):
        canvas = Image.new("RGB", (width, height + strip), FREE_COLOUR)
        canvas.paste(frame, (0, 0))
        ImageDraw.Draw(canvas).rectangle([0, height, max(0, round(width * (t + 1) / total) - 1), height + strip - 1], fill=FOV_COLOUR)
        # An adaptive palette per frame keeps the few colours exact and the file small.
        out.append(canvas.quantize(colors=64, method=0))
    frames = out
    duration = max(20, int(round(1000.0 / fps)))
    return atomic_save(
        path,
        lambda f: frames[0].save(f, format="GIF", save_all=True, append_images=frames[1:], duration=duration, loop=0, disposal=1),
    )


def render_observation(obs, *, cell: int = 12, gap: int = 2):
    """One agent's observation as a picture: its channels side by side.

    Args:
      obs: ``[C, m, m]``, e.g. one agent of :func:`env.observation.observe`
        (``C = NUM_CHANNELS``).
      cell: pixels per view cell; gap: pixels between channels.
    Returns:
      ``PIL.Image.Image`` RGB, ``C m cell + (C - 1) gap`` pixels wide and ``m cell`` high:
      values in ``[0, 1]`` in grey (1 = black), negative values (channels 10–11) in red, the
      centre cell outlined.
    Raises:
      ValueError: ``obs`` is not ``[C, m, m]``.
    """
    Image, ImageDraw = _pil()
    obs = np.asarray(obs, np.float32)
    if obs.ndim != 3 or obs.shape[1] != obs.shape[2]:
        raise ValueError(f"render_observation: expected [C, m, m], got {obs.shape}")
    c, m, _ = obs.shape
    width = c * m * cell + (c - 1) * gap
    canvas = np.full((m * cell, width, 3), 255, np.uint8)
    for k in range(c):
        v = obs[k]
        pos = np.clip(v, 0, 1)
        neg = np.clip(-v, 0, 1)
        rgb = np.stack([255 * (1 - pos), 255 * (1 - pos - neg), 255 * (1 - pos - neg)], axis=-1)
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
        x0 = k * (m * cell + gap)
        canvas[:, x0 : x0 + m * cell] = np.repeat(np.repeat(rgb, cell, axis=0), cell, axis=1)
    image = Image.fromarray(canvas, "RGB")
    draw = ImageDraw.Draw(image)
    half = m // 2
    for k in range(c):
        x0 = k * (m * cell + gap) + half * cell
        draw.rectangle([x0, half * cell, x0 + cell - 1, half * cell + cell - 1], outline=FOV_COLOUR)
    return image
