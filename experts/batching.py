"""Running one compiled program over many maps: stack their env constants.

A jitted rollout is compiled per shape of its inputs, and the shapes of
:class:`env.types.EnvParams` depend on the map (``H, W``) and its goal set (``G``). To evaluate
a planner on a suite of maps (the POGEMA mazes, the warehouse presets) with one compilation and
one vmapped rollout, every map is padded with obstacles to a common ``H x W``
(:func:`env.padding.pad_map`) and :func:`stack_params` pads the goal-set axes to a common ``G``
by repeating goal 0 (padded entries are never referenced: goal ids index the original entries
only)::

    grids = [pad_map(m, h, w) for m in maps]
    envs = [Environment(g, cfg, instance=inst) for g, inst in zip(grids, instances)]
    params = stack_params([e.params for e in envs])   # leading axis: one entry per map
    run = make_evaluation(envs[0], policy, params_axis=0)   # any env of the list runs it
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from env.types import EnvParams


def _pad_rows(x: np.ndarray, rows: int) -> np.ndarray:
    """``x`` padded along axis 0 to ``rows`` by repeating row 0 (those rows are never read)."""
    if x.shape[0] == rows:
        return x
    if x.shape[0] == 0:
        raise ValueError("cannot pad an empty goal set")
    filler = np.repeat(x[:1], rows - x.shape[0], axis=0)
    return np.concatenate([x, filler], axis=0)


def _pad_columns(x: np.ndarray, cols: int) -> np.ndarray:
    """``[N, L]`` padded along axis 1 to ``cols`` by repeating the last column."""
    if x.shape[1] == cols:
        return x
    return np.concatenate([x, np.repeat(x[:, -1:], cols - x.shape[1], axis=1)], axis=1)


def stack_params(params: Sequence[EnvParams]) -> EnvParams:
    """Stacks the constants of same-shaped maps into one batched :class:`EnvParams`.

    The maps must share ``H x W`` (see :func:`env.padding.pad_map`), the task and the agent count. Padded to
    the largest: the goal sets (never-read copies of goal 0), instance goal sequences (copies of
    the last goal; the valid lengths are kept, so cycling is unchanged) and, for instances with
    fixed starts, the unused random-start cells. Seeded MAPD order streams draw uniformly from
    ``pickup_ids``/``dropoff_ids``, so their lengths must agree.

    Returns:
      ``EnvParams`` whose every array has a leading axis of ``len(params)``.
    """
    if not params:
        raise ValueError("stack_params needs at least one EnvParams")
    shapes = {tuple(p.obstacles.shape) for p in params}
    if len(shapes) != 1:
        raise ValueError(f"stack_params: maps of different shapes {sorted(shapes)}; pad them with pad_map")
    host = [jax.tree.map(np.asarray, p) for p in params]
    g = max(p.goal_cells.shape[0] for p in host)
    padded = []
    for p in host:
        p = p.replace(goal_cells=_pad_rows(p.goal_cells, g))
        if p.distances is not None:
            p = p.replace(distances=_pad_rows(p.distances, g))
        if p.fixed_starts is not None:  # random starts are not drawn: start_cells is unused
            p = p.replace(start_cells=_pad_rows(p.start_cells, max(q.start_cells.shape[0] for q in host)))
        if p.goal_sequences is not None:
            longest = max(q.goal_sequences.shape[1] for q in host)
            p = p.replace(goal_sequences=_pad_columns(p.goal_sequences, longest))
        padded.append(p)
    try:
        return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *padded)
    except ValueError as e:  # different start-cell counts, sequence lengths, ...
        raise ValueError(f"stack_params: the maps' constants do not line up ({e})") from None
