"""Padding maps to a common shape with obstacles, at the bottom and right.

A compiled program is specialised to the map's shape, so maps that share one program are padded
to one ``H x W``: the maps of a batch evaluated as one vmapped rollout
(:func:`experts.batching.stack_params`) and the generated maps of a training stream
(:func:`env.mazegen.stream_map`). The padding is obstacles and the original cells keep their
coordinates, so nothing on the original map changes: a move off the original map and a move into
the padding are both blocked moves::

    h, w = max(m.height for m in maps), max(m.width for m in maps)
    grids = [pad_map(m, h, w) for m in maps]
"""

from __future__ import annotations

import numpy as np

from env.maps import GridMap, make_map


def _pad(shape: tuple[int, int], height: int, width: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """``np.pad``'s widths from ``shape`` to ``height x width`` (ValueError if smaller)."""
    h, w = shape
    if height < h or width < w:
        raise ValueError(f"pad_map: cannot pad a {h}x{w} map to {height}x{width}")
    return (0, height - h), (0, width - w)


def pad_obstacles(obstacles: np.ndarray, height: int, width: int) -> np.ndarray:
    """``obstacles [h, w]`` bool padded with obstacles (True) to ``[height, width]``."""
    obstacles = np.asarray(obstacles, dtype=bool)
    return np.pad(obstacles, _pad(obstacles.shape, height, width), constant_values=True)


def pad_map(grid_map: GridMap, height: int, width: int) -> GridMap:
    """``grid_map`` padded with obstacles to ``height x width``.

    Coordinates of the original cells are unchanged; pickups, drop-offs and the start/goal masks
    carry over (the padding is in neither mask).
    """
    pad = _pad(grid_map.obstacles.shape, height, width)
    return make_map(
        pad_obstacles(grid_map.obstacles, height, width),
        pickups=grid_map.pickups, dropoffs=grid_map.dropoffs,
        start_mask=np.pad(grid_map.start_mask, pad), goal_mask=np.pad(grid_map.goal_mask, pad),
        name=grid_map.name,
    )
