"""Map analysis, computed once per map on the host in numpy (SPEC §3.2).

* :func:`bfs_distances` — 4-neighbour shortest-path distance tables from a set of source cells
  (and :func:`bfs_working_bytes`, its memory besides the output);
* :func:`spread_cells` — a deterministic, evenly spread subset of a set of cells (bounded goal sets);
* :func:`connected_components` / :func:`largest_component_mask` — connectivity of the free cells;
* :func:`find_corridors` — single-file corridors and their endpoints (observation channels 10–12);
* :func:`map_stats` — the Path Finding Complexity Index (PFCI) and the numbers behind it.

Plain numpy with no Python loop over cells (the per-map constants are built once, before any
tracing). Coordinates are ``(row, col)``, row 0 at the top; distances are in moves (one move =
one 4-neighbour step).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from env.maps import GridMap

UNREACHABLE = 2**30
"""Distance of a cell that cannot be reached (obstacles included). An ``int32`` that stays far
from overflow when small numbers are added to it (``UNREACHABLE + 4096`` still fits)."""

PFCI_ALPHA = 1e-3
"""The coefficient α of the effective edge sparsity ``v_e = α / (ρ_e ρ_t)`` (the paper's value)."""

# (source, padded cell) pairs bfs_distances processes at once. The frontier BFS's scattered
# reads and writes are cache-bound, so small chunks are faster, and memory stays bounded.
_BFS_CHUNK_PAIRS = 1 << 20

# Bytes per pair of one chunk: 9 for distances, dedup stamps and visited flags, plus a margin
# for the frontier arrays.
_BFS_BYTES_PER_PAIR = 16


def _as_free(free: np.ndarray) -> np.ndarray:
    free = np.asarray(free)
    if free.ndim != 2:
        raise ValueError(f"free must be a 2-D [H, W] mask, got shape {free.shape}")
    return free.astype(bool, copy=False)


def degrees(free: np.ndarray) -> np.ndarray:
    """Number of free 4-neighbours of every cell.

    Args:
      free: ``[H, W]`` bool, True on traversable cells.
    Returns:
      ``[H, W]`` int32 in ``0..4``; 0 on obstacles (an obstacle has no edges).
    """
    free = _as_free(free)
    pad = np.pad(free, 1).astype(np.int32)
    deg = pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:]
    return np.where(free, deg, 0).astype(np.int32)


def bfs_distances(free: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """Shortest-path distances (4-neighbour moves) from each source to every cell.

    A frontier BFS for all sources at once over a flat array of ``(source, cell)`` pairs: work
    proportional to sources × free cells (not × map diameter, as a dense boolean-shift BFS),
    in chunks of sources, so memory besides the output is bounded (:func:`bfs_working_bytes`).

    Args:
      free: ``[H, W]`` bool, True on traversable cells.
      sources: ``[G, 2]`` int ``(row, col)``; each must be a free cell of the map.
    Returns:
      ``[G, H, W]`` int32: ``out[g, r, c]`` is the moves from ``sources[g]`` to ``(r, c)`` (0 at
      the source; by symmetry also the distance *to* it); :data:`UNREACHABLE` on obstacles and
      in other connected components.
    Raises:
      ValueError: a source off the map or on an obstacle (the map builders validate goals).
    """
    free = _as_free(free)
    h, w = free.shape
    src = np.asarray(sources, dtype=np.int64).reshape(-1, 2)
    g = src.shape[0]
    out = np.full((g, h, w), UNREACHABLE, dtype=np.int32)
    if g == 0:
        return out
    off_map = (src[:, 0] < 0) | (src[:, 0] >= h) | (src[:, 1] < 0) | (src[:, 1] >= w)
    if off_map.any():
        r, c = src[np.argmax(off_map)]
        raise ValueError(f"bfs_distances: source ({r}, {c}) is outside the {h}x{w} map")
    blocked = ~free[src[:, 0], src[:, 1]]
    if blocked.any():
        r, c = src[np.argmax(blocked)]
        raise ValueError(f"bfs_distances: source ({r}, {c}) is an obstacle")

    # A one-cell obstacle frame makes every neighbour index valid: flat index p of the padded
    # grid has neighbours p ± 1 and p ± (W + 2), and the frame cells are never entered.
    wp = w + 2
    cells = (h + 2) * wp
    blocked_pad = ~np.pad(free, 1).reshape(-1)
    offsets = np.array([-1, 1, -wp, wp], dtype=np.int64)
    src_flat = (src[:, 0] + 1) * wp + (src[:, 1] + 1)
    chunk = max(1, min(g, _BFS_CHUNK_PAIRS // cells))
    for g0 in range(0, g, chunk):
        gc = min(chunk, g - g0)
        # Pair index q = source_in_chunk * cells + p, so one flat array holds every BFS.
        dist = np.full(gc * cells, UNREACHABLE, dtype=np.int32)
        visited = np.tile(blocked_pad, gc)  # obstacles count as visited: never expanded into
        stamp = np.empty(gc * cells, dtype=np.int32)
        frontier = np.arange(gc, dtype=np.int64) * cells + src_flat[g0 : g0 + gc]
        dist[frontier] = 0
        visited[frontier] = True
        t = 0
        while frontier.size:
            t += 1
            cand = (frontier[:, None] + offsets[None, :]).reshape(-1)
            cand = cand[~visited[cand]]
            if not cand.size:
                break
            # Deduplicate (a cell is often reached from two frontier cells) in linear time:
            # of the pairs writing the same slot, exactly the last writer reads its own stamp.
            order = np.arange(cand.size, dtype=np.int32)
            stamp[cand] = order
            cand = cand[stamp[cand] == order]
            visited[cand] = True
            dist[cand] = t
            frontier = cand
        out[g0 : g0 + gc] = dist.reshape(gc, h + 2, wp)[:, 1:-1, 1:-1]
    return out


def bfs_working_bytes(shape: tuple[int, int], num_sources: int) -> int:
    """Upper estimate of the memory :func:`bfs_distances` needs besides its output.

    Args:
      shape: ``(H, W)`` of the map.
      num_sources: G, the number of sources.
    Returns:
      bytes (int): one chunk's working arrays, not growing with G beyond one chunk (16 MiB,
      or ``16 (H + 2) (W + 2)`` on maps over 1 Mi cells). The output is ``4 G H W`` bytes.
    """
    h, w = (int(x) for x in shape)
    cells = (h + 2) * (w + 2)
    chunk = max(1, min(int(num_sources), _BFS_CHUNK_PAIRS // cells))
    return chunk * cells * _BFS_BYTES_PER_PAIR if num_sources > 0 else 0


def hilbert_index(cells: np.ndarray, side: int) -> np.ndarray:
    """Position of each cell along a Hilbert curve covering a ``side x side`` square.

    Args:
      cells: ``[K, 2]`` int ``(row, col)``, each in ``0..side-1``.
      side: a power of two.
    Returns:
      ``[K]`` int64 in ``0..side**2 - 1``; cells consecutive on the curve are 4-neighbours, and
      every run of ``4**j`` consecutive indices (aligned to a multiple of it) fills one
      ``2**j x 2**j`` aligned block.
    """
    if side < 1 or side & (side - 1):
        raise ValueError(f"hilbert_index: side must be a power of two, got {side}")
    cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    x, y = cells[:, 1].copy(), cells[:, 0].copy()
    d = np.zeros(len(cells), dtype=np.int64)
    s = side // 2
    while s > 0:  # the classic xy2d, vectorised over cells (one pass per bit)
        rx = ((x & s) > 0).astype(np.int64)
        ry = ((y & s) > 0).astype(np.int64)
        d += s * s * ((3 * rx) ^ ry)
        flip = (ry == 0) & (rx == 1)
        x = np.where(flip, side - 1 - x, x)
        y = np.where(flip, side - 1 - y, y)
        swap = ry == 0
        x, y = np.where(swap, y, x), np.where(swap, x, y)
        s //= 2
    return d


def spread_cells(cells: np.ndarray, k: int) -> np.ndarray:
    """A deterministic subset of ``k`` cells spread evenly over the map.

    The cells are ordered along a Hilbert curve over the smallest power-of-two square holding
    them, cut into ``k`` runs of (nearly) equal count, and the middle cell of each run is kept.
    A Hilbert run is a spatially compact piece of the map, so every region gets goals in
    proportion to its cells. (A row-major stride aliases with the width; a seeded random
    choice clumps and depends on NumPy's generator streams.) Integer arithmetic only, so a map
    and a ``k`` give the same subset on every machine.

    Args:
      cells: ``[G, 2]`` int ``(row, col)``, distinct, non-negative.
      k: the subset size, >= 1.
    Returns:
      ``[min(k, G), 2]`` int32, in the order they come in ``cells`` (row-major for the
      environment's goal set, so goal ids keep that order); all of ``cells`` when ``k >= G``.
    """
    cells = np.asarray(cells).reshape(-1, 2)
    g = len(cells)
    if k >= g:
        return cells.astype(np.int32)
    side = 1 << int(cells.max()).bit_length()  # smallest power of two > every coordinate
    order = np.argsort(hilbert_index(cells, side), kind="stable")
    pick = order[(2 * np.arange(k, dtype=np.int64) + 1) * g // (2 * k)]  # middle of each run
    return cells[np.sort(pick)].astype(np.int32)


def _label_graph(n: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Connected components of an undirected graph on nodes ``0..n-1`` with edges ``u[i]–v[i]``.

    Union–find in numpy: every round hooks the larger root of each edge onto the smaller one,
    then compresses paths by pointer jumping (rounds are few, each linear in the edges).

    Returns:
      ``[n]`` int64, the smallest node index of each node's component.
    """
    parent = np.arange(n, dtype=np.int64)
    while True:
        pu, pv = parent[u], parent[v]
        differ = pu != pv
        if not differ.any():
            return parent
        lo = np.minimum(pu[differ], pv[differ])
        hi = np.maximum(pu[differ], pv[differ])
        np.minimum.at(parent, hi, lo)
        while True:  # pointer jumping until every node points at a root
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand


def _grid_edges(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat row-major indices ``(u, v)`` of every right/down pair of 4-adjacent True cells."""
    h, w = mask.shape
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    right = mask[:, :-1] & mask[:, 1:]
    down = mask[:-1, :] & mask[1:, :]
    u = np.concatenate([idx[:, :-1][right], idx[:-1, :][down]])
    v = np.concatenate([idx[:, 1:][right], idx[1:, :][down]])
    return u, v


def _component_roots(mask: np.ndarray) -> np.ndarray:
    """``[H, W]`` int64: per True cell, the row-major index of its component's first cell; -1 elsewhere."""
    h, w = mask.shape
    u, v = _grid_edges(mask)
    root = _label_graph(h * w, u, v).reshape(h, w)
    return np.where(mask, root, -1)


def connected_components(free: np.ndarray) -> np.ndarray:
    """Labels the 4-connected components of the free cells.

    Args:
      free: ``[H, W]`` bool, True on traversable cells.
    Returns:
      ``[H, W]`` int32: component label ``0..K-1`` on free cells, numbered in row-major order of
      each component's first cell (so the component holding the top-left-most free cell is 0);
      -1 on obstacles.
    """
    free = _as_free(free)
    root = _component_roots(free)
    labels = np.full(free.shape, -1, dtype=np.int32)
    if free.any():
        _, inverse = np.unique(root[free], return_inverse=True)
        labels[free] = inverse.astype(np.int32)
    return labels


def largest_component_mask(free: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool, True on the cells of the largest 4-connected free component.

    Ties go to the component with the smaller label (its first cell comes first in row-major
    order). All False when there is no free cell.
    """
    labels = connected_components(free)
    if labels.max(initial=-1) < 0:
        return np.zeros(labels.shape, dtype=bool)
    sizes = np.bincount(labels[labels >= 0])
    return labels == int(np.argmax(sizes))


def is_connected(free: np.ndarray) -> bool:
    """True when the free cells form one 4-connected component (False when there are none)."""
    return int(connected_components(free).max(initial=-1)) == 0


@dataclasses.dataclass(frozen=True, eq=False)
class Corridors:
    """The single-file corridors of a map (SPEC §3.2).

    A corridor is a maximal chain of free cells with exactly two free 4-neighbours each. Its
    endpoints are the two cells just outside the chain where it meets the rest of the map (a
    junction, or a dead-end cell); its length is chain cells + 2. Endpoints are not chain
    cells (``cell_corridor == -1``; a junction may end several corridors). Edge cases
    (``tests/test_analysis.py``):

    * a one-cell chain between two junctions is a corridor of length 3 (e.g. the corner cell
      of an open room);
    * a chain whose two ends meet the same cell (a loop off a junction) is one corridor with
      that cell as both endpoints (counted twice in its length);
    * a closed ring of degree-2 cells meeting nothing else is *not* a corridor (agents in it
      can pass each other by going round), nor is a dead-end cell right next to a junction,
      an isolated cell or an isolated pair.

    Endpoint 0 comes first in row-major order (when both are one cell, the chain end first in
    row-major order takes endpoint 0's side); ``position`` increases from endpoint 0 (0) to
    endpoint 1 (``length - 1``).

    Attributes:
      cell_corridor: ``[H, W]`` int32, corridor id ``0..C-1`` of each chain cell, -1 elsewhere.
        Ids follow row-major order of each corridor's first chain cell.
      position: ``[H, W]`` int32, each chain cell's place along its corridor, ``1..length-2``;
        -1 elsewhere.
      endpoints: ``[C, 2, 2]`` int32, ``endpoints[c, k] = (row, col)`` of endpoint ``k``.
      lengths: ``[C]`` int32, chain cells + 2.
    """

    cell_corridor: np.ndarray
    position: np.ndarray
    endpoints: np.ndarray
    lengths: np.ndarray

    @property
    def num_corridors(self) -> int:
        return int(self.lengths.shape[0])

    @property
    def num_endpoints(self) -> int:
        """Number of distinct endpoint cells (a junction shared by corridors counts once)."""
        if not self.num_corridors:
            return 0
        return int(np.unique(self.endpoints.reshape(-1, 2), axis=0).shape[0])

    @property
    def mean_length(self) -> float:
        """l_corr: mean corridor length in cells (0.0 when the map has no corridor)."""
        return float(self.lengths.mean()) if self.num_corridors else 0.0

    def chain(self, corridor: int) -> np.ndarray:
        """``[length, 2]`` int32 cells of one corridor, endpoint 0 first, endpoint 1 last."""
        rows, cols = np.nonzero(self.cell_corridor == corridor)
        order = np.argsort(self.position[rows, cols])
        inner = np.stack([rows[order], cols[order]], axis=1).astype(np.int32)
        return np.concatenate([self.endpoints[corridor, :1], inner, self.endpoints[corridor, 1:]])


def find_corridors(free: np.ndarray) -> Corridors:
    """Finds the corridors of a map (see :class:`Corridors` for the definition and edge cases).

    Vectorised: degree-2 cells are grouped into chains by union–find, and positions come from
    one multi-source BFS inside the chains from every chain's endpoint-0 end.

    Args:
      free: ``[H, W]`` bool, True on traversable cells.
    Returns:
      :class:`Corridors`.
    """
    free = _as_free(free)
    h, w = free.shape
    deg = degrees(free)
    in_chain = free & (deg == 2)
    root = _component_roots(in_chain)

    pad_chain = np.pad(in_chain, 1)
    pad_free = np.pad(free, 1)
    # Neighbour d of (r, c) in the padded frame is (r + dr + 1, c + dc + 1); order: up, down, left, right.
    steps = ((-1, 0), (1, 0), (0, -1), (0, 1))
    nb_chain = np.stack([pad_chain[1 + dr : h + 1 + dr, 1 + dc : w + 1 + dc] for dr, dc in steps])
    nb_free = np.stack([pad_free[1 + dr : h + 1 + dr, 1 + dc : w + 1 + dc] for dr, dc in steps])
    n_in = nb_chain.sum(axis=0)

    # Components without an end cell are closed rings: excluded (see Corridors).
    is_end = in_chain & (n_in < 2)
    keep_roots = np.unique(root[is_end])
    cid = np.full((h, w), -1, dtype=np.int32)
    if keep_roots.size == 0:
        return Corridors(
            cell_corridor=cid,
            position=np.full((h, w), -1, dtype=np.int32),
            endpoints=np.zeros((0, 2, 2), dtype=np.int32),
            lengths=np.zeros((0,), dtype=np.int32),
        )
    kept = in_chain & np.isin(root, keep_roots)
    cid[kept] = np.searchsorted(keep_roots, root[kept]).astype(np.int32)
    n_corr = keep_roots.size

    # "Exits": (chain end cell, outside neighbour) pairs. A chain of >= 2 cells has one exit at
    # each of its two end cells; a one-cell chain has two exits at its single cell. Every
    # kept corridor therefore has exactly two exits.
    outside = nb_free & ~nb_chain & kept[None]  # [4, H, W]
    d_idx, er, ec = np.nonzero(outside)
    dr = np.array([s[0] for s in steps])[d_idx]
    dc = np.array([s[1] for s in steps])[d_idx]
    exit_corr = cid[er, ec]
    exit_end = er * w + ec  # row-major index of the chain end cell
    exit_out = (er + dr) * w + (ec + dc)  # row-major index of the endpoint cell
    # Order the two exits of each corridor: endpoint 0 = smaller endpoint cell, ties broken
    # by the smaller chain end cell (loop corridors, whose two endpoints coincide).
    order = np.lexsort((exit_end, exit_out, exit_corr))
    exit_corr, exit_end, exit_out = exit_corr[order], exit_end[order], exit_out[order]
    assert np.array_equal(exit_corr, np.repeat(np.arange(n_corr), 2)), "each corridor has two exits"
    out_cells = exit_out.reshape(n_corr, 2)
    endpoints = np.stack([out_cells // w, out_cells % w], axis=-1).astype(np.int32)
    start_end = exit_end.reshape(n_corr, 2)[:, 0]

    # Positions: BFS inside the chain cells from each corridor's endpoint-0 end cell (one
    # source per chain, so the multi-source BFS never mixes corridors). Chains are paths, so the
    # BFS distance is the place along the chain.
    position = np.full((h, w), -1, dtype=np.int32)
    frontier = np.zeros((h, w), dtype=bool)
    frontier.reshape(-1)[start_end] = True
    unvisited = kept & ~frontier
    step = 1
    while frontier.any():
        position[frontier] = step
        p = np.pad(frontier, 1)
        nxt = p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]
        frontier = nxt & unvisited
        unvisited &= ~frontier
        step += 1
    lengths = (np.bincount(cid[kept], minlength=n_corr) + 2).astype(np.int32)
    return Corridors(cell_corridor=cid, position=position, endpoints=endpoints, lengths=lengths)


@dataclasses.dataclass(frozen=True)
class MapStats:
    """Size, connectivity and PFCI numbers of a map (SPEC §3.2).

    Attributes:
      height, width: map size in cells.
      free_cells: |V|, traversable cells.
      num_edges: |E|, ordered pairs of 4-adjacent free cells (each adjacency counted in both
        directions, the convention that reproduces the paper's table).
      rho_e: edge density ``2|E| / (|V|(|V|-1))`` (0 when |V| < 2).
      rho_t: traversable density, free cells / all cells.
      v_e: effective edge sparsity ``α / (ρ_e ρ_t)``, α = 1e-3 (``inf`` when ρ_e = 0).
      l_corr: mean corridor length in cells (0 when the map has no corridor).
      num_corridors: number of corridors.
      num_endpoints: distinct corridor endpoint cells.
      pickups, dropoffs: numbers of MAPD pickup and drop-off cells.
    """

    height: int
    width: int
    free_cells: int
    num_edges: int
    rho_e: float
    rho_t: float
    v_e: float
    l_corr: float
    num_corridors: int
    num_endpoints: int
    pickups: int
    dropoffs: int

    def to_dict(self) -> dict:
        """The fields as a plain ``dict`` (JSON-ready: ints and floats)."""
        return dataclasses.asdict(self)


def map_stats(grid_map: GridMap, corridors: Corridors | None = None) -> MapStats:
    """Computes :class:`MapStats` of a map.

    Args:
      grid_map: the map.
      corridors: its :func:`find_corridors` result, if already computed.
    """
    free = grid_map.free
    v = int(free.sum())
    e = int(degrees(free).sum())  # sum of degrees = ordered neighbour pairs
    cells = grid_map.height * grid_map.width
    rho_t = v / cells
    rho_e = 2.0 * e / (v * (v - 1)) if v > 1 else 0.0
    v_e = PFCI_ALPHA / (rho_e * rho_t) if rho_e > 0 else float("inf")
    corr = corridors if corridors is not None else find_corridors(free)
    return MapStats(
        height=grid_map.height,
        width=grid_map.width,
        free_cells=v,
        num_edges=e,
        rho_e=float(rho_e),
        rho_t=float(rho_t),
        v_e=float(v_e),
        l_corr=corr.mean_length,
        num_corridors=corr.num_corridors,
        num_endpoints=corr.num_endpoints,
        pickups=int(grid_map.pickups.shape[0]),
        dropoffs=int(grid_map.dropoffs.shape[0]),
    )
