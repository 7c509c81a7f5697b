"""Per-map corridor tables for the observation (SPEC §3.6, channels 10–12), built once on the host.

:func:`env.analysis.find_corridors` describes a map's corridors (chain cells, their place along
the chain, the two endpoints). The observation needs two more static tables, built here in
numpy so that the jitted observation only gathers: the normalised endpoint difference of every
corridor (:func:`corridor_deltas`, channels 10–11) and, for every cell and action, which
corridor a move touches and in which direction along it (:func:`move_tables`, channel 12).
:func:`build` makes all of them.
"""

from __future__ import annotations

import numpy as np

from env.analysis import Corridors, find_corridors
from env.types import ACTION_DELTAS, NUM_ACTIONS


def corridor_deltas(corridors: Corridors) -> np.ndarray:
    """Normalised endpoint differences of the corridors (observation channels 10–11).

    ``delta[c] = (endpoint 1 - endpoint 0) / (length - 1)``: endpoint 0 is first in row-major
    order (so ``delta_row >= 0``, and ``delta_col >= 0`` when ``delta_row == 0``); ``length - 1``
    is the moves between the endpoints along the corridor, so ``|delta_row| + |delta_col| <= 1``,
    with equality for a corridor that never turns back (straight: ``(0, 1)`` or ``(1, 0)``; an
    L of 3 + 4 moves: ``(3/7, ±4/7)``); a loop corridor (one junction twice) is ``(0, 0)``.

    Args:
      corridors: :func:`env.analysis.find_corridors` of the map (C corridors).
    Returns:
      ``[C + 1, 2]`` float32 ``(delta_row, delta_col)``; the last row (id ``C``, "no corridor")
      is zero.
    """
    c = corridors.num_corridors
    out = np.zeros((c + 1, 2), np.float32)
    if c:
        diff = (corridors.endpoints[:, 1] - corridors.endpoints[:, 0]).astype(np.float32)
        out[:c] = diff / np.maximum(corridors.lengths - 1, 1)[:, None].astype(np.float32)
    return out


def move_tables(corridors: Corridors) -> tuple[np.ndarray, np.ndarray]:
    """Which corridor each move touches and its direction along it.

    Direction ``+1`` is towards endpoint 1 (the place along the chain increases), ``-1``
    towards endpoint 0, ``0`` for staying. For cell ``u``, action ``a``, ``v = u + delta(a)``:

    * ``u`` a chain cell of corridor ``c``: the move touches ``c``; NOOP or a move into an
      obstacle / off the map has direction 0; a move to a chain cell of ``c`` has the sign of
      ``position(v) - position(u)``; a move out to an endpoint leaves by endpoint 0 (-1) from
      position 1 and by endpoint 1 (+1) from position ``length - 2`` (a one-cell chain is both:
      the endpoint it steps onto decides, endpoint 0 checked first);
    * ``u`` not a chain cell, ``v`` a chain cell of ``c`` (``u`` is then an endpoint): the
      move *enters* ``c``, +1 from endpoint 0 at position 1, -1 from endpoint 1 at position
      ``length - 2``;
    * otherwise no corridor (id ``C``). A loop corridor (one junction twice) follows the same
      rule: the chain end the move uses decides.

    Args:
      corridors: :func:`env.analysis.find_corridors` of the map (C corridors, map ``[H, W]``).
    Returns:
      ``(corridor [H, W, 5] int32 in 0..C (C = none), direction [H, W, 5] int32 in {-1, 0, 1})``,
      indexed by the cell the move starts from and the action (env encoding).
    """
    cid = corridors.cell_corridor
    pos = corridors.position
    h, w = cid.shape
    c = corridors.num_corridors
    corridor = np.full((h, w, NUM_ACTIONS), c, np.int32)
    direction = np.zeros((h, w, NUM_ACTIONS), np.int32)
    if c == 0:
        return corridor, direction
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    lengths = corridors.lengths
    ep = corridors.endpoints  # [C, 2, 2]
    in_chain = cid >= 0
    cu = np.where(in_chain, cid, 0)
    for a in range(NUM_ACTIONS):  # five vectorised passes over the whole map
        dr, dc = ACTION_DELTAS[a]
        vr, vc = rows + dr, cols + dc
        inside = (vr >= 0) & (vr < h) & (vc >= 0) & (vc < w)
        vr_s, vc_s = np.clip(vr, 0, h - 1), np.clip(vc, 0, w - 1)
        cv = np.where(inside, cid[vr_s, vc_s], -1)
        pv = np.where(inside, pos[vr_s, vc_s], -1)

        # From a chain cell: the move touches that cell's corridor.
        same = in_chain & (cv == cid) & (a != 0)
        at_ep0 = (vr == ep[cu, 0, 0]) & (vc == ep[cu, 0, 1])
        at_ep1 = (vr == ep[cu, 1, 0]) & (vc == ep[cu, 1, 1])
        leave0 = in_chain & (cv < 0) & (a != 0) & at_ep0 & (pos == 1)
        leave1 = in_chain & (cv < 0) & (a != 0) & at_ep1 & (pos == lengths[cu] - 2) & ~leave0
        d_from = np.where(same, np.sign(pv - pos), 0) - leave0 + leave1

        # From outside the chains (an endpoint) into a chain cell: the move enters it.
        cv0 = np.where(cv >= 0, cv, 0)
        enter = ~in_chain & (cv >= 0)
        from_ep0 = (rows == ep[cv0, 0, 0]) & (cols == ep[cv0, 0, 1]) & (pv == 1)
        from_ep1 = (rows == ep[cv0, 1, 0]) & (cols == ep[cv0, 1, 1]) & (pv == lengths[cv0] - 2)
        d_enter = np.where(from_ep0, 1, np.where(from_ep1, -1, 0))

        corridor[..., a] = np.where(in_chain, cid, np.where(enter, cv, c))
        direction[..., a] = np.where(in_chain, d_from, np.where(enter, d_enter, 0))
    return corridor, direction


def build(free: np.ndarray) -> tuple[Corridors, np.ndarray, np.ndarray, np.ndarray]:
    """Corridors of a map and all their observation tables.

    Args:
      free: ``[H, W]`` bool, True on traversable cells.
    Returns:
      ``(corridors, deltas [C + 1, 2] float32, move_corridor [H, W, 5] int32,
      move_direction [H, W, 5] int32)``.
    """
    corridors = find_corridors(free)
    move_corridor, move_direction = move_tables(corridors)
    return corridors, corridor_deltas(corridors), move_corridor, move_direction
