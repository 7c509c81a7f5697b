"""Seeded generators of POGEMA-like training maps: mazes and random grids (host-side numpy).

::

    obstacles = generate("mazes", 7)                  # [H, W] bool, True = wall
    grid_map = load_generated("generated:random:7")   # a GridMap (what load_map returns)

The shipped ``mazes`` policy must never see POGEMA's evaluation mazes, so it trains on maps
generated here whose statistics match them (``python -m env.mazegen`` prints generated against
validation statistics; no generated maze of seeds 0-511 equals a validation maze other than
the two wall-less ones, ``tests/test_mazegen.py``). Generators are pure functions of
``(seed, parameters)`` drawing from :class:`SplitMix64` (Python integers), not from NumPy's
``Generator``, whose streams NumPy does not promise to keep: a seed names the same map on every
machine. Families (:data:`FAMILIES`): ``mazes`` (:func:`generate_maze`) and ``random``
(:func:`generate_random`); a map's free cells are one 4-connected component of at least
``min_free`` cells (enough for 64 agents' starts and goals).

Map specs (:func:`parse_spec`): ``generated:FAMILY:SEED`` is one map at its own size, every free
cell a start and a goal; ``generated:FAMILY`` is the held-out map of seed 0, or, as the training
``env.map``, a stream of fresh maps of one padded shape (:func:`stream_map`, :func:`stream_seed`;
stream seeds are at least ``2**32``, so a map named by a smaller seed is never trained on).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Iterable, Optional, Union

import numpy as np

from env.analysis import is_connected, largest_component_mask, map_stats
from env.errors import InputError
from env.maps import GridMap, make_map
from env.padding import pad_obstacles

PREFIX = "generated:"
"""Map specs that start with this name generated maps (:func:`parse_spec`)."""

MAX_SEED = 2**63
"""Seeds are integers in ``[0, MAX_SEED)``."""

STREAM_BASE = 2**32
"""Every stream seed is at least this (seeds below it are held out from training streams)."""

_MASK64 = (1 << 64) - 1
_STREAM_SALT = 0x73747265616D  # stream_seed's own hash stream


class SplitMix64:
    """A tiny, portable PRNG (SplitMix64 over Python ints): the same numbers everywhere.

    Args:
      *words: integers (any sign; taken mod ``2**64``) mixed into the initial state, e.g.
        ``(family salt, seed)``.
    """

    def __init__(self, *words: int):
        state = 0x9E3779B97F4A7C15
        for w in words:
            state = self._mix((state ^ (int(w) & _MASK64)) + 0x9E3779B97F4A7C15)
        self.state = state

    @staticmethod
    def _mix(z: int) -> int:
        z &= _MASK64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        return z ^ (z >> 31)

    def next(self) -> int:
        """The next 64-bit word (an int in ``[0, 2**64)``)."""
        self.state = (self.state + 0x9E3779B97F4A7C15) & _MASK64
        return self._mix(self.state)

    def below(self, n: int) -> int:
        """An int in ``[0, n)`` (multiply-shift; bias below ``n / 2**64``)."""
        return (self.next() * int(n)) >> 64

    def uniform(self, low: float = 0.0, high: float = 1.0) -> float:
        """A float in ``[low, high)`` (53 random bits)."""
        return low + (high - low) * ((self.next() >> 11) / float(1 << 53))

    def weighted(self, weights) -> int:
        """An index drawn with probability proportional to ``weights`` (non-negative floats)."""
        total = float(sum(weights))
        u = self.uniform(0.0, total)
        for i, w in enumerate(weights):
            u -= w
            if u < 0.0:
                return i
        return len(weights) - 1

    def sample(self, n: int, k: int) -> np.ndarray:
        """``k`` distinct ints of ``[0, n)`` (partial Fisher-Yates), ``[k]`` int64 in draw order."""
        pool = list(range(n))
        for i in range(k):
            j = i + self.below(n - i)
            pool[i], pool[j] = pool[j], pool[i]
        return np.asarray(pool[:k], dtype=np.int64)


# ----------------------------------------------------------------------------- families
@dataclasses.dataclass(frozen=True)
class MazeParams:
    """Parameters of the ``mazes`` family (defaults: fitted to POGEMA's validation mazes).

    Attributes:
      sizes: odd side lengths; height and width are drawn independently.
      height_weights, width_weights: their probabilities (the validation mazes' frequencies of
        17, 19 and 21 rows and columns).
      fill: range of the wall budget, drawn uniformly per map: ``fill * H * W / length`` walks are
        started (a walk lays at most ``2 * length + 1`` wall cells; crowded lattices stop walks
        early, so the density saturates near 0.4).
      length: range of the steps per walk (inclusive), drawn per map.
      go_straight: range of the weight of keeping the walk's direction (the other free
        directions weigh ``1 - go_straight`` each), drawn per map.
      border: probability that a walk starts on the border (grows a wall in from outside)
        rather than at a lattice point.
      min_free: the map keeps at least this many free cells (walls stop growing there).
    """

    sizes: tuple[int, ...] = (17, 19, 21)
    height_weights: tuple[float, ...] = (0.14, 0.36, 0.50)
    width_weights: tuple[float, ...] = (0.22, 0.35, 0.43)
    fill: tuple[float, float] = (0.0, 0.9)
    length: tuple[int, int] = (1, 5)
    go_straight: tuple[float, float] = (0.75, 0.85)
    border: float = 0.1
    min_free: int = 160

    def __post_init__(self):
        if not self.sizes or any(s < 3 or s % 2 == 0 for s in self.sizes):
            raise InputError(f"maze params: sizes must be odd and >= 3, got {self.sizes}")
        for name in ("height_weights", "width_weights"):
            w = getattr(self, name)
            if len(w) != len(self.sizes) or min(w) < 0 or sum(w) <= 0:
                raise InputError(f"maze params: {name} must give a non-negative weight per size, got {w}")
        if not (0 <= self.fill[0] <= self.fill[1]) or not (1 <= self.length[0] <= self.length[1]):
            raise InputError(f"maze params: bad fill {self.fill} or length {self.length} range")
        if not (0 <= self.go_straight[0] <= self.go_straight[1] <= 1) or not 0 <= self.border <= 1:
            raise InputError(f"maze params: go_straight {self.go_straight} and border {self.border} must be in [0, 1]")
        if not 1 <= self.min_free <= min(self.sizes) ** 2:
            raise InputError(f"maze params: min_free must be in [1, {min(self.sizes) ** 2}], got {self.min_free}")

    @property
    def max_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the largest map (the stream's padded shape)."""
        return max(self.sizes), max(self.sizes)


@dataclasses.dataclass(frozen=True)
class RandomParams:
    """Parameters of the ``random`` family (defaults: POGEMA's validation random maps).

    Attributes:
      sizes: side lengths, height and width drawn independently and uniformly.
      density: range of the obstacle probability per cell, drawn uniformly per map.
      min_component: a draw whose largest free component holds less than this fraction of its
        free cells is replaced by the next draw of the same stream (POGEMA's validation random
        maps: at least 0.907), so filling the pockets changes the density little.
      min_free: the map (its largest free component) keeps at least this many free cells; a
        draw with fewer is replaced likewise.
    """

    sizes: tuple[int, ...] = (17, 18, 19, 20, 21)
    density: tuple[float, float] = (0.1, 0.3)
    min_component: float = 0.9
    min_free: int = 160

    def __post_init__(self):
        if not self.sizes or min(self.sizes) < 1:
            raise InputError(f"random params: sizes must be positive, got {self.sizes}")
        if not 0 <= self.density[0] <= self.density[1] < 1:
            raise InputError(f"random params: density must be a range in [0, 1), got {self.density}")
        if not 0 <= self.min_component <= 1:
            raise InputError(f"random params: min_component must be in [0, 1], got {self.min_component}")
        if not 1 <= self.min_free <= min(self.sizes) ** 2:
            raise InputError(f"random params: min_free must be in [1, {min(self.sizes) ** 2}], got {self.min_free}")

    @property
    def max_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the largest map (the stream's padded shape)."""
        return max(self.sizes), max(self.sizes)


Params = Union[MazeParams, RandomParams]

# Family name -> (salt of its seeds, default parameters). The salt keeps the families' streams
# apart: seed s of ``mazes`` and seed s of ``random`` share no random numbers.
FAMILIES: dict[str, tuple[int, Params]] = {
    "mazes": (0x6D617A6573, MazeParams()),
    "random": (0x72616E646F6D, RandomParams()),
}


def generate_maze(seed: int, params: MazeParams = MazeParams()) -> np.ndarray:
    """One maze: ``[H, W]`` bool obstacles (True = wall), H and W odd from ``params.sizes``.

    Walls are trees of segments on the lattice of odd-odd cells (a *pillar* at each lattice
    point, a *connector* between two lattice points two cells apart), grown by random walks that
    prefer to go straight and only step onto free lattice points; a walk may also start on the
    border (a wall grows in from outside). Two different trees never touch, not even diagonally
    (diagonally touching connectors share a lattice point), and each touches the border at most
    once, so the walls enclose nothing: the free cells are one 4-connected component (checked
    by :func:`generate` anyway), at least ``params.min_free`` of them. A pure function of
    ``(seed, params)``.
    """
    rng = SplitMix64(FAMILIES["mazes"][0], seed)
    h = params.sizes[rng.weighted(params.height_weights)]
    w = params.sizes[rng.weighted(params.width_weights)]
    fill = rng.uniform(*params.fill)
    length = params.length[0] + rng.below(params.length[1] - params.length[0] + 1)
    straight = rng.uniform(*params.go_straight)
    walls = np.zeros((h, w), dtype=bool)
    free = h * w
    lat_r, lat_c = (h - 1) // 2, (w - 1) // 2  # lattice points: rows 1, 3, ..., h-2 (same for columns)
    # Border roots: just outside the map, facing a lattice point (-1, c), (h, c), (r, -1), (r, w).
    border_roots = ([(-1, 2 * j + 1) for j in range(lat_c)] + [(h, 2 * j + 1) for j in range(lat_c)]
                    + [(2 * i + 1, -1) for i in range(lat_r)] + [(2 * i + 1, w) for i in range(lat_r)])
    walks = int(fill * h * w / length)
    for _ in range(walks):
        if free <= params.min_free:
            break
        if rng.uniform() < params.border:
            r, c = border_roots[rng.below(len(border_roots))]
        else:
            r, c = 2 * rng.below(lat_r) + 1, 2 * rng.below(lat_c) + 1
            if not walls[r, c]:
                walls[r, c] = True  # a new tree (a pillar until the walk moves)
                free -= 1
        direction = (0, 0)
        for _ in range(length):
            if free <= params.min_free + 1:  # a step lays two cells
                break
            options = [(dr, dc) for dr, dc in ((-2, 0), (2, 0), (0, -2), (0, 2))
                       if 1 <= r + dr <= h - 2 and 1 <= c + dc <= w - 2]
            weights = [straight if d == direction else 1.0 - straight for d in options]
            if direction not in options:
                weights = [1.0] * len(options)
            dr, dc = direction = options[rng.weighted(weights)]
            if walls[r + dr, c + dc]:
                continue  # bumped into a wall: the step is lost (the walk turns and tries again)
            walls[r + dr // 2, c + dc // 2] = walls[r + dr, c + dc] = True
            free -= 2
            r, c = r + dr, c + dc
    return walls


_MAX_DRAWS = 1000  # random maps: draws before giving up on min_free


def generate_random(seed: int, params: RandomParams = RandomParams()) -> np.ndarray:
    """One random map: ``[H, W]`` bool obstacles, each cell blocked with a per-map probability.

    Free cells outside the largest 4-connected free component are turned into obstacles (the map
    is connected); a draw whose largest component has fewer than ``params.min_free`` cells or
    less than ``params.min_component`` of the free cells is replaced by the next draw of the
    same stream (a pure function of ``(seed, params)``).
    """
    rng = SplitMix64(FAMILIES["random"][0], seed)
    for _ in range(_MAX_DRAWS):
        h = params.sizes[rng.below(len(params.sizes))]
        w = params.sizes[rng.below(len(params.sizes))]
        density = rng.uniform(*params.density)
        cut = int(density * 2**53)
        cells = np.array([(rng.next() >> 11) < cut for _ in range(h * w)], dtype=bool).reshape(h, w)
        main = largest_component_mask(~cells)
        kept = int(main.sum())
        if kept >= params.min_free and kept >= params.min_component * (~cells).sum():
            return ~main
    raise InputError(f"random params: {_MAX_DRAWS} draws of seed {seed} had fewer than {params.min_free} connected "
                     f"free cells (lower min_free or the density)")


def family_params(family: str) -> Params:
    """The default parameters of ``family`` (InputError naming the known families)."""
    if family not in FAMILIES:
        raise InputError(f"generated maps: unknown family {family!r} (one of {', '.join(FAMILIES)})")
    return FAMILIES[family][1]


def generate(family: str, seed: int, params: Optional[Params] = None) -> np.ndarray:
    """``[H, W]`` bool obstacles of map ``seed`` of ``family`` (``params``: its parameters;
    default: the family's). The free cells are connected and at least ``params.min_free``."""
    params = family_params(family) if params is None else params
    seed = check_seed(seed)
    walls = generate_maze(seed, params) if family == "mazes" else generate_random(seed, params)
    if not is_connected(~walls):  # guaranteed by construction; a generator bug must not train
        raise AssertionError(f"generated:{family}:{seed}: the free cells are not connected")
    return walls


def check_seed(seed) -> int:
    """``seed`` as an int in ``[0, MAX_SEED)`` (InputError otherwise)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < MAX_SEED:
        raise InputError(f"generated maps: a seed must be an integer in [0, 2**63), got {seed!r}")
    return int(seed)


# ----------------------------------------------------------------------------- specs
_SPEC = re.compile(r"generated:([a-z]+)(?::([0-9]{1,19}))?", re.ASCII)


def parse_spec(spec: str) -> tuple[str, Optional[int]]:
    """``"generated:FAMILY[:SEED]"`` -> ``(family, seed or None)``.

    Raises:
      InputError: one line naming ``spec``: not of that form, an unknown family, a seed out of
        ``[0, 2**63)``.
    """
    m = _SPEC.fullmatch(spec) if isinstance(spec, str) else None
    if m is None:
        raise InputError(f"{spec}: a generated map is generated:FAMILY or generated:FAMILY:SEED "
                         f"(FAMILY one of {', '.join(FAMILIES)}, SEED a decimal integer in [0, 2**63))")
    family, seed = m.group(1), m.group(2)
    if family not in FAMILIES:
        raise InputError(f"{spec}: unknown generated map family {family!r} (one of {', '.join(FAMILIES)})")
    if seed is not None and int(seed) >= MAX_SEED:
        raise InputError(f"{spec}: the seed must be below 2**63")
    return family, None if seed is None else int(seed)


def is_stream(spec: str) -> bool:
    """True when ``spec`` names a stream of generated maps (``generated:FAMILY``, no seed).

    Any other string is False (also a malformed ``generated:`` spec: :func:`parse_spec` says why).
    """
    if not isinstance(spec, str) or not spec.startswith(PREFIX):
        return False
    try:
        return parse_spec(spec)[1] is None
    except InputError:
        return False


def load_generated(spec: str) -> GridMap:
    """The map a ``generated:`` spec names: ``generated:FAMILY:SEED``
    at its own size with every free cell a start and a goal; ``generated:FAMILY`` is seed 0.

    Raises:
      InputError: a malformed spec (:func:`parse_spec`).
    """
    family, seed = parse_spec(spec)
    seed = 0 if seed is None else seed
    return make_map(generate(family, seed), name=f"{PREFIX}{family}:{seed}")


def stream_seed(run_seed: int, iteration: int) -> int:
    """Seed of the stream map of the chunk starting at ``iteration`` of a run seeded ``run_seed``.

    A SplitMix64 hash of ``(run_seed, iteration)`` (any integers) into ``[2**32, 2**63)``: never
    a held-out seed below :data:`STREAM_BASE`, different runs' sequences independent (a
    collision is a 2**-63 event), and a function of the chunk's first iteration alone, not of
    the chunks before it, so a resumed run meets the maps of the uninterrupted one.
    """
    word = SplitMix64(_STREAM_SALT, run_seed, iteration).next()
    return STREAM_BASE + word % (MAX_SEED - STREAM_BASE)


def stream_map(family: str, seed: int, params: Optional[Params] = None) -> GridMap:
    """Map ``seed`` of ``family`` laid out for a training stream (fixed shapes).

    The map is padded with obstacles at the bottom and right to ``params.max_shape``, and
    exactly ``params.min_free`` free cells are start cells and ``params.min_free`` (another
    seeded subset) goal cells, so :class:`env.environment.Environment` builds ``[K, 2]`` start
    and goal sets with K = ``min_free`` on every map of the stream (with ``env.max_goal_cells``
    below K, the goal set is that many of them).

    Returns:
      a :class:`GridMap` of shape ``params.max_shape`` named ``generated:FAMILY:SEED``.
    """
    params = family_params(family) if params is None else params
    walls = generate(family, seed, params)
    height, width = params.max_shape
    padded = pad_obstacles(walls, height, width)
    cells = np.argwhere(~padded)  # [F, 2] row-major
    rng = SplitMix64(FAMILIES[family][0], seed, 0x737562)  # the subsets' own stream
    k = params.min_free
    start_mask = np.zeros_like(padded)
    goal_mask = np.zeros_like(padded)
    for mask in (start_mask, goal_mask):
        pick = cells[rng.sample(len(cells), k)]
        mask[pick[:, 0], pick[:, 1]] = True
    return make_map(padded, start_mask=start_mask, goal_mask=goal_mask, name=f"{PREFIX}{family}:{seed}")


def max_corridors(family: str, params: Optional[Params] = None) -> int:
    """An upper bound on the corridor count of a stream map (the observation tables' padding):
    the cell count of the padded shape (corridors are disjoint runs of free cells)."""
    params = family_params(family) if params is None else params
    h, w = params.max_shape
    return h * w


# ----------------------------------------------------------------------------- statistics
STAT_NAMES = ("height", "width", "density", "free_cells", "l_corr", "v_e", "largest_component")


def map_statistics(obstacles: np.ndarray) -> dict[str, float]:
    """Statistics of one map: ``obstacles [H, W]`` bool -> ``{name: value}`` for
    :data:`STAT_NAMES`: sides (cells), obstacle density (fraction of cells), free cells, PFCI
    (``l_corr`` in cells, ``v_e`` dimensionless; :func:`env.analysis.map_stats`) and the
    fraction of free cells in the largest 4-connected free component."""
    obstacles = np.asarray(obstacles, dtype=bool)
    s = map_stats(make_map(obstacles))
    free = int((~obstacles).sum())
    return {"height": s.height, "width": s.width, "density": float(obstacles.mean()), "free_cells": free,
            "l_corr": s.l_corr, "v_e": s.v_e,
            "largest_component": float(largest_component_mask(~obstacles).sum() / free)}


def summarize(maps: Iterable[np.ndarray]) -> dict[str, tuple[float, float]]:
    """``{name: (mean, std)}`` of :func:`map_statistics` over ``maps`` (each ``[H, W]`` bool
    obstacles; GridMaps are accepted too)."""
    rows = [map_statistics(getattr(m, "obstacles", m)) for m in maps]
    if not rows:
        raise ValueError("summarize: no maps")
    return {k: (float(np.mean([r[k] for r in rows])), float(np.std([r[k] for r in rows]))) for k in STAT_NAMES}


def _main() -> None:  # python -m env.mazegen: generated against validation statistics
    import os

    shared = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "maps")
    columns = []
    for family in FAMILIES:
        columns.append((f"{family} generated", summarize(generate(family, s) for s in range(256))))
        path = os.path.join(shared, family, "maps.yaml")
        if os.path.exists(path):
            from env.maps import load_pogema_maps_yaml

            columns.append((f"{family} validation", summarize(load_pogema_maps_yaml(path).values())))
    print("statistic".ljust(18) + "".join(name.ljust(20) for name, _ in columns))
    for k in STAT_NAMES:
        digits = 4 if k == "v_e" else 3 if k in ("density", "largest_component") else 2
        print(k.ljust(18) + "".join(f"{col[k][0]:.{digits}f} ± {col[k][1]:.{digits}f}".ljust(20) for _, col in columns))


if __name__ == "__main__":
    _main()
