"""The agents' observation: NUM_CHANNELS planes of ``m × m`` cells around each agent (SPEC §3.6).

::

    tables = make_observation_tables(env)            # once per map, on the host
    obs = observe(env.params, state, tables)         # [N, NUM_CHANNELS, 11, 11] bfloat16, jitted
    obs = observe_batch(env.params, states, tables)  # [B, N, NUM_CHANNELS, 11, 11] for B states

Agent ``i`` at ``(r, c)`` sees view cell ``[a, b]`` = map cell ``(r - m//2 + a, c - m//2 + b)``:
it sits at the centre ``[m//2, m//2]``, rows go down and columns right as on the map. Values
are in ``[-1, 1]``; :func:`observe` documents every channel (:data:`CHANNEL_NAMES` names them).
:func:`observe_scalars` is an optional small vector beside the planes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from env import corridor_tables
from env.analysis import UNREACHABLE
from env.errors import InputError
from env.paths import distance_to_goal, predict_paths
from env.types import DROPPING, EnvParams, EnvState

NUM_CHANNELS = 13
"""Observation planes per agent: the channel axis of ``[..., NUM_CHANNELS, m, m]``."""
DEFAULT_FOV = 11
"""Default side ``m`` of the square view, in cells."""
NUM_SCALARS = 4
"""Length of the :func:`observe_scalars` vector per agent."""

CHANNEL_NAMES = (
    "obstacles",
    "own goal",
    "own working state",
    "others' positions",
    "others' goals",
    "others' working states",
    "own predicted path",
    "others at t+1",
    "others at t+2",
    "others at t+3",
    "corridor delta row",
    "corridor delta col",
    "corridor blocked",
)
"""Short names of the NUM_CHANNELS channels, in order (for plots and reports)."""

# Each step the agents are rasterised once into a padded int32 *map word* per map cell; one
# gather crops every viewer's window, and whole-word operations (SWAR) turn it into a view
# cell's *code word*: 2 bits per channel ch at bits 2ch, 2ch + 1 (0, 1, 2 mean 0, 0.5, 1; a
# binary channel's 1 is the high bit; the delta channels' slots, bits 20–23, hold corridor
# facts). Every map-word fact sits at the bit it becomes; counts are "exactly one" (low bit) /
# "two or more" (high bit), so "another agent" is high | (low & ~own mark) on all at once.
_B_OBST = 1 << 1  # channel 0: obstacle, or outside the map
_B_OWN_GOAL = 1 << 3  # channel 1 (a viewer mark)
_S_OWN_PHASE = 4  # channel 2: shift of the viewer's phase code
_B_OCC = 1 << 7  # channel 3: an agent stands here
_S_PHASE = 10  # channel 5: shift of the occupant's phase code (2 bits)
_B_GOAL_ONE = 1 << 8  # channel 4: agents whose goal is here (the count's low bit; high bit 9)
_B_PATH = 1 << 13  # channel 6
_PRED_STEPS = 3
_B_PRED_ONE = tuple(1 << (14 + 2 * k) for k in range(_PRED_STEPS))  # channels 7–9: agents at t+1+k
_S_FWD, _S_BWD = 20, 21  # this cell's corridor holds an agent heading -1 or 0 / +1 or 0
_S_IN_ONE, _S_IN_MORE = 22, 23  # agents inside this cell's corridor: exactly one / two or more
_S_BLOCKED = 25  # channel 12
_COUNT_ONE = _B_GOAL_ONE | _B_PRED_ONE[0] | _B_PRED_ONE[1] | _B_PRED_ONE[2]
_KEEP = _B_OBST | _B_OCC | (3 << _S_PHASE) | (_COUNT_ONE << 1)  # map bits copied into the code word
_AT_CENTRE = _B_OCC | (3 << _S_PHASE)  # the viewer stands at the centre: not "another agent"
_MARK_BITS = 32
_DELTA_ROW, _DELTA_COL = 10, 11


@struct.dataclass
class ObservationTables:
    """Per-map constants of the observation, built once by :func:`make_observation_tables`.

    A pytree (pass it to jitted functions as an argument, not a closure constant). C is the
    number of corridors; id ``C`` stands for "no corridor".
    """

    cell_corridor: jax.Array  # [H, W] int32 corridor id of each chain cell, C elsewhere
    corridor_delta: jax.Array  # [C + 1, 2] float32 normalised endpoint difference, 0 for id C
    move_corridor: jax.Array  # [H, W, 5] int32 corridor a move from the cell touches, C = none
    move_direction: jax.Array  # [H, W, 5] int32 that move's direction along it: -1, 0, +1

    @property
    def num_corridors(self) -> int:
        return int(self.corridor_delta.shape[0]) - 1


def make_observation_tables(source, num_corridors: int | None = None) -> ObservationTables:
    """Builds the corridor tables of a map on the host (numpy), once.

    Args:
      source: an :class:`env.environment.Environment`, an :class:`env.maps.GridMap`, an
        :class:`env.types.EnvParams`, or an ``[H, W]`` bool obstacle array (True = blocked).
      num_corridors: pad the tables to this many corridors (default: the map's own count), so
        that the tables of different maps of one size share shapes: ``jax.vmap`` over them, or
        one compilation for all of them.
    Returns:
      :class:`ObservationTables` (device arrays).
    Raises:
      InputError: ``num_corridors`` is below the map's corridor count.
    """
    if hasattr(source, "grid_map"):  # Environment
        obstacles = source.grid_map.obstacles
    elif hasattr(source, "obstacles"):  # GridMap or EnvParams
        obstacles = source.obstacles
    else:
        obstacles = source
    free = ~np.asarray(obstacles, dtype=bool)
    corridors, deltas, move_corridor, move_direction = corridor_tables.build(free)
    c = corridors.num_corridors
    size = c if num_corridors is None else int(num_corridors)
    if size < c:
        raise InputError(f"num_corridors: the map has {c} corridors, more than the {size} asked for")
    # Id ``size`` is "no corridor"; padding rows c..size-1 are corridors no cell belongs to.
    cell_corridor = np.where(corridors.cell_corridor >= 0, corridors.cell_corridor, size).astype(np.int32)
    move_corridor = np.where(move_corridor < c, move_corridor, size).astype(np.int32)
    deltas = np.concatenate([deltas[:c], np.zeros((size + 1 - c, 2), np.float32)])
    return ObservationTables(
        cell_corridor=jnp.asarray(cell_corridor),
        corridor_delta=jnp.asarray(deltas),
        move_corridor=jnp.asarray(move_corridor),
        move_direction=jnp.asarray(move_direction),
    )


def check_fov(fov) -> int:
    """Validates a field-of-view size: an odd integer >= 3. Returns it as ``int``.

    Raises:
      InputError: even, too small or not an integer.
    """
    if isinstance(fov, bool) or not isinstance(fov, (int, np.integer)):
        raise InputError(f"fov: must be an odd integer >= 3, got {fov!r}")
    if fov < 3 or fov % 2 == 0:
        raise InputError(f"fov: must be an odd integer >= 3 (the agent sits at the centre), got {fov}")
    return int(fov)


def phase_value(phases: jax.Array) -> jax.Array:
    """Working state as a number: IDLE 0, PICKING 0.5, DROPPING 1. ``[N]`` int -> ``[N]`` float32."""
    return phases.astype(jnp.float32) / DROPPING


def project_to_view(offsets: jax.Array, half: int) -> jax.Array:
    """Projects offsets onto the ``(2 half + 1)``-square view (channel 1's rule, exact integers).

    Args:
      offsets: ``[..., 2]`` int32 ``(dr, dc)`` from the viewer to a cell.
      half: ``m // 2``.
    Returns:
      ``[..., 2]`` int32: the offsets themselves when ``max(|dr|, |dc|) <= half``; otherwise
      ``sgn * round(|offset| * half / max(|dr|, |dc|))`` per coordinate, halves rounded away from
      zero, which lies on the view's border ring.
    """
    a = jnp.abs(offsets)
    big = jnp.max(a, axis=-1, keepdims=True)
    scaled = (2 * a * half + big) // jnp.maximum(2 * big, 1)  # round(a * half / big), ties up
    return jnp.where(big > half, jnp.sign(offsets) * scaled, offsets).astype(jnp.int32)


def _moves_to_actions(cells_from: jax.Array, cells_to: jax.Array) -> jax.Array:
    """Env action of each one-step move ``[..., 2] -> [..., 2]`` (NOOP when it stays)."""
    dr = cells_to[..., 0] - cells_from[..., 0]
    dc = cells_to[..., 1] - cells_from[..., 1]
    # LEFT 1 (0, -1), RIGHT 2 (0, +1), UP 3 (-1, 0), DOWN 4 (+1, 0); NOOP 0.
    return jnp.where(dc < 0, 1, jnp.where(dc > 0, 2, jnp.where(dr < 0, 3, jnp.where(dr > 0, 4, 0)))).astype(jnp.int32)


def _marks(rows: jax.Array, cols: jax.Array, bits, m: int) -> jax.Array:
    """Marked view cells as one ``int32`` bit plane per viewer, without a scatter.

    Mark ``k`` of viewer ``n`` sits at view cell ``(rows[n, k], cols[n, k])`` (nowhere when the
    row is outside ``0..m-1``) and sets ``bits[k]`` (distinct single bits). Bit ``bits[k]`` of
    ``out[n, a, b]`` is set exactly when ``a == rows[n, k]`` and ``b == cols[n, k]``: the AND
    of a per-row and a per-column mask, so the cost is ``O(N m K)`` compares plus one AND per
    view cell.

    Args:
      rows, cols: ``[N, K]`` int32 view coordinates; bits: ``K`` distinct powers of two < 2**31.
    Returns:
      ``[N, m, m]`` int32.
    """
    idx = jnp.arange(m, dtype=jnp.int32)
    bits = jnp.asarray(bits, jnp.int32)  # [K]
    row_mask = jnp.sum(jnp.where(rows[:, None, :] == idx[None, :, None], bits, 0), axis=-1, dtype=jnp.int32)
    col_mask = jnp.sum(jnp.where(cols[:, None, :] == idx[None, :, None], bits, 0), axis=-1, dtype=jnp.int32)
    return row_mask[:, :, None] & col_mask[:, None, :]


def _in_own_loop(pred: jax.Array, fn, *args):
    """``fn(*args)``, computed by a loop of its own over its operands' buffers (XLA:CPU only).

    XLA:CPU would fuse the map-word computation into the window gather (recomputing it for
    every view cell that reads a map cell), the per-view-cell computation into the output loop
    (repeating it per channel), and the final ``[N, NUM_CHANNELS, m*m] -> [N, NUM_CHANNELS, m,
    m]`` reshape into that loop (a badly vectorising ``m``-long inner axis); no public knob
    stops it, and it drops optimisation barriers on CPU. It never fuses across a conditional:
    the operands of ``lax.cond`` are materialised, its branch is compiled on its own, and a
    reshape of its result is a free bitcast. ``pred`` must be true at run time (the other branch
    returns zeros); it is traced so that XLA cannot fold the conditional away. Under ``vmap``
    with a batched ``pred`` the conditional becomes a select (correct, slower). On GPU/TPU a
    conditional costs a predicate round trip to the host, so ``fn`` is called directly there.
    """
    if jax.default_backend() != "cpu":
        return fn(*args)
    shapes = jax.eval_shape(fn, *args)
    return jax.lax.cond(pred, fn, lambda *_: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), *args)


def _value_bits(dtype) -> tuple[np.dtype, tuple[int, int, int]]:
    """The unsigned type of ``dtype``'s width and the bit patterns of 0, 0.5 and 1 in it."""
    dtype = np.dtype(dtype)
    if not np.issubdtype(dtype, np.floating) and dtype != jnp.bfloat16:
        raise InputError(f"observe: dtype must be a floating type (bfloat16, float16, float32), got {dtype}")
    if dtype.itemsize not in (2, 4):
        raise InputError(f"observe: dtype must be 16 or 32 bits wide, got {dtype}")
    uint = np.dtype(np.uint16 if dtype.itemsize == 2 else np.uint32)
    patterns = np.array([0.0, 0.5, 1.0], dtype=dtype).view(uint)
    return uint, tuple(int(p) for p in patterns)


@functools.partial(jax.jit, static_argnames=("fov", "dtype"))
def observe(
    params: EnvParams,
    state: EnvState,
    tables: ObservationTables,
    fov: int = DEFAULT_FOV,
    dtype=jnp.bfloat16,
) -> jax.Array:
    """The NUM_CHANNELS-plane observation of every agent.

    Channels (``o[i, ch]``, values in ``[-1, 1]``; "other" never counts the viewer itself):

    ====  ======================================================================================
     0    obstacles: 1 on blocked cells and on cells outside the map.
     1    own current goal: 1 at the goal cell when it is in view; else *projected onto the
          border ring* along the ray from the centre (:func:`project_to_view`): straight north
          -> top-centre cell, far south-east on the diagonal -> bottom-right corner. IDLE
          (no goal): empty.
     2    own working state, a constant plane: IDLE 0, PICKING 0.5, DROPPING 1 (``mapf`` /
          ``lmapf`` agents are DROPPING throughout).
     3    other agents' positions: 1 where another agent stands.
     4    other agents' goals in view: 1 where at least one other agent's goal is (the
          viewer's own goal counts only if another agent shares it); IDLE agents have none.
     5    other agents' working states at their positions (IDLE 0, PICKING 0.5, DROPPING 1).
     6    own predicted path: 1 on its cells at ``t+1 .. t+m//2`` (:func:`env.paths.predict_paths`,
          the shared tie-break; it stays put on the goal, so an agent on its goal, IDLE or
          with no path marks its own centre cell).
     7–9  other agents' predicted positions at ``t+1``, ``t+2``, ``t+3`` (the same predictions,
          ignoring other agents): 1 where at least one other agent is predicted.
     10   corridor cells: ``delta_row`` of that corridor's endpoints, normalised;
     11   corridor cells: ``delta_col``; ``delta = (endpoint 1 - endpoint 0) / (length - 1)``
          (:func:`env.corridor_tables.corridor_deltas`). 0 off corridors.
     12   corridor blocked: 1 on every chain cell of a corridor ``K`` blocked for the viewer.
    ====  ======================================================================================

    Corridors are :func:`env.analysis.find_corridors`'s; "inside" means on a chain cell.
    Channel 12: the *heading* of an agent inside ``K`` is the direction along ``K`` of its
    predicted next move (+1 towards endpoint 1, -1 towards endpoint 0, 0 when it stays; see
    :mod:`env.corridor_tables`); the viewer's *direction through* ``K`` is the direction of its
    predicted moves ``t -> t+1 .. t+m//2-1 -> t+m//2`` that move inside, into or out of ``K``
    (0 when none does). ``K`` is blocked when that direction ``d != 0`` and another agent inside
    ``K`` (anywhere along it, also out of view) heads ``-d`` or 0, or when ``d == 0`` and another
    agent is inside ``K``.

    Pure and jitted (``fov``, ``dtype`` static); ``jax.vmap`` over ``state`` (and
    ``params``/``tables`` of same-shaped maps) batches it.

    Args:
      params: map constants, built with ``distances`` (the predicted paths need them).
      state: :class:`EnvState` of one environment (``positions [N, 2]``, ``goals [N]``, ...).
      tables: :func:`make_observation_tables` of the same map.
      fov: m, the view's side in cells; odd, >= 3.
      dtype: a 16- or 32-bit float. The default bfloat16 is exact for channels 0–9 and 12
        (values 0, 0.5, 1); channels 10–11 are ratios ``k / (length - 1)`` rounded to 8
        significant bits (exactly 0, ±0.5, ±1 for straight and one-cell corridors). It halves
        the memory of ``T × B × N × NUM_CHANNELS × m × m`` rollout buffers against float32
        (uint8 would need a scale and offset for the signed channels 10–11). Values are built
        as integer bit patterns and bit-cast (no float arithmetic).
    Returns:
      ``[N, NUM_CHANNELS, m, m]`` of ``dtype``, values in ``[-1, 1]``.
    Raises:
      InputError: ``fov`` even or below 3, a non-float ``dtype``, or ``params`` without
        distances (at trace time).
    """
    m = check_fov(fov)
    uint, (_, p_half, p_one) = _value_bits(dtype)
    if params.distances is None:
        raise InputError("observe: the environment was built with distances=False; the observation needs the distance tables")
    half = m // 2
    h, w = params.obstacles.shape
    hp, wp = h + 2 * half, w + 2 * half
    n = state.positions.shape[0]
    c_none = tables.corridor_delta.shape[0] - 1
    pos = state.positions.astype(jnp.int32)  # [N, 2]
    goals = state.goals
    has_goal = goals >= 0
    goal_cell = jnp.where(has_goal[:, None], params.goal_cells[jnp.maximum(goals, 0)], pos)  # [N, 2]

    # Predicted trajectories t+1..t+horizon: one call serves channels 6, 7–9 and 12.
    horizon = max(half, _PRED_STEPS)
    path = predict_paths(params, pos, goals, horizon)  # [T, N, 2]
    path_from = jnp.concatenate([pos[None], path[:-1]], axis=0)
    actions = _moves_to_actions(path_from, path)  # [T, N] the predicted moves

    # ---- corridor headings (channel 12): per corridor, who is inside and which way it heads ----
    my_corr = tables.cell_corridor[pos[:, 0], pos[:, 1]]  # [N], c_none off corridors
    heading = tables.move_direction[pos[:, 0], pos[:, 1], actions[0]]  # [N] first move's direction
    inside = my_corr < c_none
    contrib = jnp.stack([heading <= 0, heading >= 0, jnp.ones_like(inside)], axis=-1) & inside[:, None]
    per_corr = jnp.zeros((c_none + 1, 3), jnp.int32).at[my_corr].add(contrib.astype(jnp.int32))
    per_corr = jnp.minimum(per_corr, jnp.array([1, 1, 2], jnp.int32))

    # ---- the map word: every agent rasterised once into one padded int32 plane ----
    def one_more(count, one_bit):  # a saturating count as "exactly one" / "two or more" bits
        return jnp.where(count == 1, one_bit, 0) | jnp.where(count >= 2, one_bit << 1, 0)

    cid_pad = jnp.pad(tables.cell_corridor, half, constant_values=c_none).reshape(-1)  # [Hp*Wp]
    corr = per_corr[cid_pad]  # [Hp*Wp, 3]: one gather per map cell, not per view cell
    word = (
        jnp.where(jnp.pad(params.obstacles, half, constant_values=True).reshape(-1), _B_OBST, 0)
        | (corr[:, 0] << _S_FWD)
        | (corr[:, 1] << _S_BWD)
        | one_more(corr[:, 2], 1 << _S_IN_ONE)
    )

    def flat(cells):
        return (cells[..., 0] + half) * wp + (cells[..., 1] + half)

    # Positions are distinct (the dynamics are collision-free), so adding into a cell is exact.
    word = word.at[flat(pos)].add(_B_OCC | (state.phases.astype(jnp.int32) << _S_PHASE))
    counts = jnp.zeros((1 + _PRED_STEPS, hp * wp), jnp.int32)
    counts = counts.at[0, flat(goal_cell)].add(has_goal.astype(jnp.int32))
    for k in range(_PRED_STEPS):
        counts = counts.at[1 + k, flat(path[k])].add(1)
    word = word | one_more(counts[0], _B_GOAL_ONE)
    for k in range(_PRED_STEPS):
        word = word | one_more(counts[1 + k], _B_PRED_ONE[k])

    # Corridor deltas as the output dtype's bit patterns (16-bit types: both in one int32).
    delta_bits = jax.lax.bitcast_convert_type(tables.corridor_delta.astype(dtype), uint).astype(jnp.uint32)  # [C+1, 2]
    planes = [word, cid_pad]
    if uint == np.uint16:
        planes.append((delta_bits[cid_pad, 0] << 16 | delta_bits[cid_pad, 1]).astype(jnp.int32))
    else:
        planes += [delta_bits[cid_pad, 0].astype(jnp.int32), delta_bits[cid_pad, 1].astype(jnp.int32)]
    planes = jnp.stack(planes).reshape(len(planes), hp, wp)
    # Computed once per map cell: fused into the gather below, XLA would recompute the map word
    # for every view cell that reads it (each map cell is read by up to m*m viewers).
    always = tables.corridor_delta[-1, 0] == 0  # a true predicate XLA cannot fold (see below)
    planes = _in_own_loop(always, lambda x: x, planes)

    # ---- one gather: every viewer's window of every plane ----
    def crop(r, c):
        return jax.lax.dynamic_slice(planes, (0, r, c), (planes.shape[0], m, m))

    win = jax.vmap(crop)(pos[:, 0], pos[:, 1])  # [N, P, m, m]
    w_word, w_cid = win[:, 0], win[:, 1]

    # ---- the viewer's own marks: its goal (projected; exact), its predicted cells ----
    def rel(cells):  # view coordinates; off-view cells are pushed out of range
        r = cells - pos + half
        ok = jnp.all((r >= 0) & (r < m), axis=-1)
        return jnp.where(ok[:, None], r, -1)

    goal_proj = jnp.where(has_goal[:, None], project_to_view(goal_cell - pos, half) + half, -1)
    own_marks = jnp.stack([goal_proj, jnp.where(has_goal[:, None], rel(goal_cell), -1), *(rel(path[k]) for k in range(_PRED_STEPS))], axis=1)
    own = _marks(own_marks[..., 0], own_marks[..., 1], (_B_OWN_GOAL, _B_GOAL_ONE, *_B_PRED_ONE), m)
    own_path = jnp.zeros((n, m, m), bool)
    path_rel = jnp.stack([rel(path[k]) for k in range(half)], axis=1)  # [N, half, 2], in the view
    for i in range(0, half, _MARK_BITS - 1):  # one bit per path step, 31 steps per word
        k = min(half - i, _MARK_BITS - 1)
        own_path = own_path | (_marks(path_rel[:, i : i + k, 0], path_rel[:, i : i + k, 1], [1 << j for j in range(k)], m) != 0)

    # ---- channel 12: the viewer's direction through each view cell's corridor ----
    mv_corr = tables.move_corridor[path_from[:half, :, 0], path_from[:half, :, 1], actions[:half]]  # [half, N]
    mv_dir = tables.move_direction[path_from[:half, :, 0], path_from[:half, :, 1], actions[:half]]
    mv_corr = jnp.where(mv_dir != 0, mv_corr, -1)  # a move with no direction says nothing
    through = jnp.zeros((n, m, m), jnp.int32)
    for k in range(half):  # a shortest path never reverses inside a corridor: no cancellation
        through = through + jnp.where(w_cid == mv_corr[k][:, None, None], mv_dir[k][:, None, None], 0)
    # Against +1: agents heading -1 or 0 (the viewer itself heads +1 there, so it is not among
    # them); no direction: any agent inside other than the viewer. Cells off corridors have all
    # three facts 0 (the "no corridor" row of per_corr), so they are never blocked.
    own_in = (w_cid == my_corr[:, None, None]).astype(jnp.int32)
    others_inside = ((w_word >> _S_IN_MORE) | ((w_word >> _S_IN_ONE) & (1 - own_in))) & 1
    blocked = jnp.where(through > 0, w_word >> _S_FWD, jnp.where(through < 0, w_word >> _S_BWD, others_inside)) & 1

    # ---- the code word of every view cell, by whole-word operations ----
    centre = np.zeros((m, m), bool)
    centre[half, half] = True
    keep = jnp.asarray(np.where(centre, _KEEP & ~_AT_CENTRE, _KEEP), jnp.int32)  # [m, m]
    code_word = (
        (w_word & keep)
        | (((w_word & ~own) & _COUNT_ONE) << 1)  # counts other than the viewer's own
        | (own & _B_OWN_GOAL)
        | jnp.where(own_path, _B_PATH, 0)
        | (state.phases.astype(jnp.int32) << _S_OWN_PHASE)[:, None, None]
        | (blocked << _S_BLOCKED)
    )

    # The code words and the cropped windows (whose delta planes are read as they are) are
    # materialised as the conditional's operands and decoded inside it (see _in_own_loop).
    mm = m * m
    first_delta = 2  # planes: word, corridor id, then the delta bit patterns

    def decode(code_word, win):
        # One pass: channel ch reads its 2-bit code or a delta, as integer bit patterns
        # (0, 0.5, 1 without a select) bit-cast once: no float arithmetic in the loop.
        code_word = code_word.reshape(n, 1, mm)
        deltas = win.reshape(n, win.shape[1], mm)[:, first_delta:]
        ch = jnp.arange(NUM_CHANNELS, dtype=jnp.int32)[None, :, None]
        code = (code_word >> (2 * ch)) & 3
        value = ((code + 1) >> 1) * p_half + (code >> 1) * (p_one - p_half)
        if uint == np.uint16:  # both deltas in one word: row in the high half, col in the low
            delta = (deltas[:, :1] >> jnp.where(ch == _DELTA_ROW, 16, 0)) & 0xFFFF
        else:
            delta = jnp.where(ch == _DELTA_ROW, deltas[:, :1], deltas[:, 1:2])
        value = jnp.where((ch == _DELTA_ROW) | (ch == _DELTA_COL), delta, value)
        return jax.lax.bitcast_convert_type(value.astype(uint), dtype)  # [N, NUM_CHANNELS, m*m]

    return _in_own_loop(always, decode, code_word, win).reshape(n, NUM_CHANNELS, m, m)


def observe_batch(params: EnvParams, states: EnvState, tables: ObservationTables, fov: int = DEFAULT_FOV,
                  params_axis: int | None = None, dtype=jnp.bfloat16) -> jax.Array:
    """:func:`observe` over a batch of environments: ``[B, N, NUM_CHANNELS, m, m]``.

    The one binding of the observation that training, evaluation, the rollout engine
    (:mod:`env.rollout`) and :class:`env.wrappers.ObservationWrapper` use. The map's ``tables``
    are an argument like ``params`` (never closure constants of the compiled program), so one
    compiled program serves every map of the same shape. ``params_axis``: ``None`` (one map for
    the batch) or 0 (``params`` and ``tables`` carry the batch axis too).
    """
    one = lambda p, s, t: observe(p, s, t, fov, dtype)
    return jax.vmap(one, in_axes=(params_axis, 0, params_axis))(params, states, tables)


@jax.jit
def observe_scalars(params: EnvParams, state: EnvState) -> jax.Array:
    """A small vector per agent to pass beside the planes (optional; the planes do not need it).

    Args:
      params: map constants with ``distances``; state: one environment's state.
    Returns:
      ``[N, 4]`` float32: ``(dr, dc)`` offset from the agent to its goal and the BFS distance to
      it, each divided by ``max(H, W)``, then the working state (IDLE 0, PICKING 0.5,
      DROPPING 1). An agent with no goal (IDLE) or an unreachable one has offset and distance 0.
    """
    h, w = params.obstacles.shape
    scale = float(max(h, w))
    has_goal = state.goals >= 0
    goal_cell = params.goal_cells[jnp.maximum(state.goals, 0)]
    d = distance_to_goal(params, state.goals, state.positions)
    ok = has_goal & (d < UNREACHABLE)
    offset = jnp.where(ok[:, None], goal_cell - state.positions, 0).astype(jnp.float32) / scale
    dist = jnp.where(ok, d, 0).astype(jnp.float32) / scale
    return jnp.concatenate([offset, dist[:, None], phase_value(state.phases)[:, None]], axis=-1)

