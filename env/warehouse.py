"""A parametric warehouse map generator and the paper's warehouse presets (SPEC §3.1).

::

    grid_map = generate(WarehouseSpec(block_rows=4, stations=4), seed=0)
    grid_map = make_preset("warehouse_small")          # a named spec of PRESETS

A warehouse is a storage area of shelf blocks (obstacles) separated by aisles, ringed by a
free border aisle, optionally walled, with drop-off stations on the map border
(:class:`WarehouseSpec` has the knobs). Pickup cells are the free cells 4-adjacent to a shelf,
drop-offs the stations. Every free cell is connected: only the largest floor component is kept.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from env.analysis import largest_component_mask
from env.errors import InputError
from env.maps import GridMap, make_map

LAYOUTS = ("rows", "columns", "zones")
SIDES = ("left", "right", "top", "bottom")


@dataclasses.dataclass(frozen=True)
class WarehouseSpec:
    """Parameters of a generated warehouse (lengths in cells).

    Attributes:
      shelf_length: length of a shelf block along its aisle.
      shelf_depth: depth of a shelf block across the aisles.
      block_rows: number of rows of shelf blocks (stacked across the aisles).
      block_cols: number of blocks in each row (along the aisles).
      aisle_width: width of the aisles between two rows of blocks (1 = single-file).
      cross_aisle_width: width of the cross aisles between two blocks of one row.
      border_width: width of the free aisle ringing the storage area.
      wall: an obstacle frame around the whole map (stations are bays cut into it).
      layout: ``rows`` (aisles run left–right), ``columns`` (``rows`` transposed: aisles
        top–bottom) or ``zones`` (a ``zone_grid`` of storage zones split by main aisles,
        oriented as a checkerboard of rows and columns zones).
      zone_grid: ``(zone rows, zone cols)`` of the ``zones`` layout; each zone has the
        footprint of a rows zone of ``block_rows × block_cols`` blocks.
      zone_aisle_width: width of the main aisles between zones (``zones`` layout).
      stations: number of drop-off stations, evenly spaced on ``station_sides``; with ``wall``
        a station is a bay cut into the wall off the border aisle, without it a cell of the
        outermost free ring.
      station_sides: sides of the map carrying stations, split among them evenly.
      merge_prob: probability (seeded) that the cross aisle between two neighbouring blocks
        is closed (a longer shelf); at least one cross aisle per block row stays open.
      remove_prob: probability (seeded) that a shelf block is left out (an open floor patch).
    """

    shelf_length: int = 10
    shelf_depth: int = 2
    block_rows: int = 8
    block_cols: int = 4
    aisle_width: int = 1
    cross_aisle_width: int = 2
    border_width: int = 1
    wall: bool = True
    layout: str = "rows"
    zone_grid: tuple[int, int] = (2, 2)
    zone_aisle_width: int = 2
    stations: int = 8
    station_sides: tuple[str, ...] = ("left", "right")
    merge_prob: float = 0.0
    remove_prob: float = 0.0

    def validate(self, name: str = "warehouse spec") -> None:
        """Raises :class:`InputError` naming the first bad field."""
        positive = ("shelf_length", "shelf_depth", "block_rows", "block_cols", "aisle_width")
        for f in positive:
            if int(getattr(self, f)) < 1:
                raise InputError(f"{name}: {f} must be >= 1, got {getattr(self, f)}")
        for f in ("cross_aisle_width", "border_width", "zone_aisle_width", "stations"):
            if int(getattr(self, f)) < 0:
                raise InputError(f"{name}: {f} must be >= 0, got {getattr(self, f)}")
        if self.layout not in LAYOUTS:
            raise InputError(f"{name}: layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if len(self.zone_grid) != 2 or min(self.zone_grid) < 1:
            raise InputError(f"{name}: zone_grid must be two positive integers, got {self.zone_grid}")
        bad = [s for s in self.station_sides if s not in SIDES]
        if bad:
            raise InputError(f"{name}: unknown station side {bad[0]!r} (expected {', '.join(SIDES)})")
        if self.stations and not self.station_sides:
            raise InputError(f"{name}: {self.stations} stations but no station_sides")
        for f in ("merge_prob", "remove_prob"):
            p = float(getattr(self, f))
            if not 0.0 <= p <= 1.0:
                raise InputError(f"{name}: {f} must be in [0, 1], got {p}")
        if self.stations and self.border_width == 0 and not self.wall:
            # Stations would have to sit on shelf cells at the map edge.
            raise InputError(f"{name}: stations need border_width >= 1 or wall=True")


def _rows_zone(
    spec: WarehouseSpec, rng: np.random.Generator, n_rows: int, n_cols: int, length: int, depth: int,
    aisle: int, cross: int,
) -> np.ndarray:
    """Shelf mask of a rows-oriented block array (aisles left–right), with variation.

    Returns ``[n_rows*depth + (n_rows-1)*aisle, n_cols*length + (n_cols-1)*cross]`` bool.
    """
    h = n_rows * depth + (n_rows - 1) * aisle
    w = n_cols * length + (n_cols - 1) * cross
    shelf = np.zeros((max(h, 0), max(w, 0)), dtype=bool)
    if n_rows < 1 or n_cols < 1:
        return shelf
    # Draw every variate whatever the probabilities, so that a spec's map for a given seed
    # does not change its random stream when only one probability is changed.
    keep = rng.random((n_rows, n_cols)) >= spec.remove_prob
    merge = rng.random((n_rows, max(n_cols - 1, 0))) < spec.merge_prob
    reopen = rng.integers(0, max(n_cols - 1, 1), size=n_rows)
    # A gap closes only between two kept blocks. Keep at least one gap of every block row
    # open, so that the aisles above and below a row stay linked even without a border aisle.
    closed = merge & keep[:, :-1] & keep[:, 1:]
    if n_cols > 1:
        full = closed.all(axis=1)
        merge[full, reopen[full]] = False
    for i in range(n_rows):
        r0 = i * (depth + aisle)
        for j in range(n_cols):
            c0 = j * (length + cross)
            if keep[i, j]:
                shelf[r0 : r0 + depth, c0 : c0 + length] = True
            if j + 1 < n_cols and merge[i, j] and keep[i, j] and keep[i, j + 1]:
                shelf[r0 : r0 + depth, c0 + length : c0 + length + cross] = True
    return shelf


def _storage(spec: WarehouseSpec, rng: np.random.Generator) -> np.ndarray:
    """Shelf mask ``[Hs, Ws]`` bool of the storage area (no border aisle, no wall)."""
    args = (spec.shelf_length, spec.shelf_depth, spec.aisle_width, spec.cross_aisle_width)
    if spec.layout == "rows":
        return _rows_zone(spec, rng, spec.block_rows, spec.block_cols, *args)
    if spec.layout == "columns":
        return _rows_zone(spec, rng, spec.block_rows, spec.block_cols, *args).T
    # zones: every zone has the footprint of the rows zone; a columns zone fits as many
    # transposed blocks as that footprint holds and is centred in it.
    zh = spec.block_rows * spec.shelf_depth + (spec.block_rows - 1) * spec.aisle_width
    zw = spec.block_cols * spec.shelf_length + (spec.block_cols - 1) * spec.cross_aisle_width
    n_zr, n_zc = spec.zone_grid
    gap = spec.zone_aisle_width
    shelf = np.zeros((n_zr * zh + (n_zr - 1) * gap, n_zc * zw + (n_zc - 1) * gap), dtype=bool)
    for i in range(n_zr):
        for j in range(n_zc):
            if (i + j) % 2 == 0:
                zone = _rows_zone(spec, rng, spec.block_rows, spec.block_cols, *args)
            else:
                # Transposed blocks: `depth` wide, `length` tall; they stand in columns.
                n_c = (zw + spec.aisle_width) // (spec.shelf_depth + spec.aisle_width)
                n_r = (zh + spec.cross_aisle_width) // (spec.shelf_length + spec.cross_aisle_width)
                zone = _rows_zone(spec, rng, n_c, n_r, *args).T
            r0 = i * (zh + gap) + (zh - zone.shape[0]) // 2
            c0 = j * (zw + gap) + (zw - zone.shape[1]) // 2
            shelf[r0 : r0 + zone.shape[0], c0 : c0 + zone.shape[1]] = zone
    return shelf


def _side_cells(side: str, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edge cells of one side of an ``h × w`` map.

    Returns ``(rows, cols, inward)``: ``[n]`` int arrays of the cells, and the ``(dr, dc)`` step
    from them into the map.
    """
    if side in ("left", "right"):
        rows = np.arange(h)
        cols = np.full(h, 0 if side == "left" else w - 1)
        inward = np.array([0, 1 if side == "left" else -1])
    else:
        cols = np.arange(w)
        rows = np.full(w, 0 if side == "top" else h - 1)
        inward = np.array([1 if side == "top" else -1, 0])
    return rows, cols, inward


def _place_stations(spec: WarehouseSpec, free: np.ndarray, name: str) -> list[tuple[int, int]]:
    """Station cells on the requested sides, evenly spaced; opens wall bays when ``spec.wall``."""
    h, w = free.shape
    sides = list(dict.fromkeys(spec.station_sides))
    counts = [spec.stations // len(sides) + (k < spec.stations % len(sides)) for k in range(len(sides))] if sides else []
    out = []
    for side, n in zip(sides, counts):
        if n == 0:
            continue
        # With a wall the station is the wall cell whose inward neighbour is free border aisle;
        # without one it is a free cell of the outermost row/column.
        rows, cols, (dr, dc) = _side_cells(side, h, w)
        if spec.wall:
            ok = free[rows + dr, cols + dc]
        else:
            ok = free[rows, cols]
        cand = np.stack([rows[ok], cols[ok]], axis=1)
        if len(cand) < n:
            raise InputError(f"{name}: {n} stations do not fit on the {side} side ({len(cand)} places)")
        # Evenly spaced over the candidates, centred (the middle of each of n equal slices).
        picks = ((np.arange(n) + 0.5) * len(cand) / n).astype(int)
        out.extend((int(r), int(c)) for r, c in cand[picks])
    return out


def generate(spec: WarehouseSpec, seed: int = 0, name: str = "warehouse") -> GridMap:
    """Builds a warehouse map from a spec.

    Args:
      spec: the layout parameters.
      seed: seed of the variation (block removal and merging); irrelevant when both
        probabilities are 0.
      name: the map's name.
    Returns:
      A :class:`GridMap` ``[H, W]`` with ``H = Hs + 2*(border_width + wall)`` (and ``W`` alike)
      for a storage area ``Hs × Ws``; pickups = free cells 4-adjacent to a shelf (row-major
      order), dropoffs = the stations (in side order, then along each side).
    Raises:
      InputError: an invalid spec (the message names the field).
    """
    spec.validate(name)
    rng = np.random.default_rng(seed)
    storage = _storage(spec, rng)
    m = spec.border_width + int(spec.wall)
    shelf = np.pad(storage, m)
    h, w = shelf.shape
    wall = np.zeros((h, w), dtype=bool)
    if spec.wall:
        wall[[0, -1], :] = True
        wall[:, [0, -1]] = True
    # Safety net for specs whose floor falls apart (e.g. one block column and no border aisle):
    # only the largest floor component is kept, pockets cut off from it are filled with shelf.
    free = ~(shelf | wall)
    main = largest_component_mask(free)
    shelf |= free & ~main
    # Stations go on the kept floor (or, with a wall, into bays that open onto it), so they
    # are connected by construction.
    stations = _place_stations(spec, main, name)
    station_mask = np.zeros((h, w), dtype=bool)
    for r, c in stations:
        station_mask[r, c] = True
    free = main | station_mask
    obstacles = ~free
    pad = np.pad(shelf, 1)
    by_shelf = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
    pickups = np.argwhere(free & by_shelf & ~station_mask)
    return make_map(obstacles, pickups=pickups, dropoffs=stations, name=name)


PRESETS: dict[str, WarehouseSpec] = {
    # 50x84: 9 rows of 5 blocks of 4x14 shelves; single-file aisles (corridors of 16) between
    # the rows, two-wide cross aisles, a two-wide border aisle, stations in the side walls.
    "warehouse_small": WarehouseSpec(
        shelf_length=14, shelf_depth=4, block_rows=9, block_cols=5, aisle_width=1,
        cross_aisle_width=2, border_width=2, wall=True, stations=8, station_sides=("left", "right"),
    ),
    # 73x93: 10 rows of 5 blocks of 6x17 shelves, single-file aisles both ways.
    "warehouse_large": WarehouseSpec(
        shelf_length=17, shelf_depth=6, block_rows=10, block_cols=5, aisle_width=1,
        cross_aisle_width=1, border_width=1, wall=True, stations=8, station_sides=("left", "right"),
    ),
    # 93x99: 15 rows of 6 blocks of 5x15 shelves.
    "warehouse_huge": WarehouseSpec(
        shelf_length=15, shelf_depth=5, block_rows=15, block_cols=6, aisle_width=1,
        cross_aisle_width=1, border_width=1, wall=True, stations=8, station_sides=("left", "right"),
    ),
    # 93x99, the same footprint as huge with shallower (4-deep) shelves, 18 rows of 6 blocks.
    "warehouse_huge2": WarehouseSpec(
        shelf_length=15, shelf_depth=4, block_rows=18, block_cols=6, aisle_width=1,
        cross_aisle_width=1, border_width=1, wall=True, stations=8, station_sides=("left", "right"),
    ),
    # 75x129, the out-of-distribution map: a 2x3 checkerboard of zones of short 5x6 islands,
    # alternately lying and standing, a lattice of short single-file aisles instead of long
    # rows of racks, stations on all four sides.
    "warehouse_huge3": WarehouseSpec(
        shelf_length=6, shelf_depth=5, block_rows=6, block_cols=6, aisle_width=1,
        cross_aisle_width=1, border_width=1, wall=True, layout="zones", zone_grid=(2, 3),
        zone_aisle_width=1, stations=16, station_sides=("left", "right", "top", "bottom"),
    ),
    "warehouse_tiny": WarehouseSpec(
        shelf_length=4, shelf_depth=1, block_rows=3, block_cols=2, cross_aisle_width=1,
        border_width=1, wall=False, stations=2, station_sides=("left",),
    ),
}
"""Named warehouse specs; ``warehouse_tiny`` (a 7x11 map for tests and demos) is not one of the
paper's maps. The others reproduce the paper's ρ_e, ρ_t, v_e and l_corr (:data:`PRESET_TARGETS`)
within 5% (``separ map-info NAME`` prints a preset's numbers; ``tests/test_warehouse.py``)."""

PRESET_SEEDS: dict[str, int] = {}
"""Variation seed of each preset (0 when absent)."""

PRESET_TARGETS: dict[str, dict[str, float]] = {
    "warehouse_small": {"rho_e": 0.0038, "rho_t": 0.3346, "v_e": 0.7777, "l_corr": 14.6842},
    "warehouse_large": {"rho_e": 0.0030, "rho_t": 0.2060, "v_e": 1.6402, "l_corr": 13.2436},
    "warehouse_huge": {"rho_e": 0.0020, "rho_t": 0.2233, "v_e": 2.2189, "l_corr": 11.7480},
    "warehouse_huge2": {"rho_e": 0.0018, "rho_t": 0.2478, "v_e": 2.2567, "l_corr": 11.3565},
    "warehouse_huge3": {"rho_e": 0.0015, "rho_t": 0.2920, "v_e": 2.2610, "l_corr": 6.7557},
}
"""The paper's map metrics (its table of PFCI values) that the presets reproduce."""


def make_preset(name: str) -> GridMap:
    """The map of a named preset (see :data:`PRESETS`).

    Raises:
      InputError: unknown name (the message lists the presets).
    """
    if name not in PRESETS:
        raise InputError(f"{name}: unknown warehouse preset (presets: {', '.join(sorted(PRESETS))})")
    return generate(PRESETS[name], seed=PRESET_SEEDS.get(name, 0), name=name)
