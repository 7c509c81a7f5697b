"""Where the agents stand and where their predecessors go: the grid side of decoding (SPEC §5).

Two optional decoder features read the agents' grid positions:

* **bound predecessor tokens** (``ModelConfig.bind``): the token of a decided agent j also
  carries a projection of ô_j, and the deciding agent k sees, in a ``(2w+1) x (2w+1)`` window
  around its cell (``w = ModelConfig.bind_window``), every cell a predecessor claimed as its
  next cell and the action of every predecessor standing there (:func:`window_features`);
* **the decoding shield** (``ModelConfig.shield``): an action mask forbidding moves into
  obstacles or off the map, into a cell a predecessor claimed, and swaps with a predecessor;
  an agent whose cell a predecessor claimed may not stay while it has a free move. One step of
  PIBT's priority inheritance is looked ahead: a move into the cell of an undecided agent is
  masked when that agent would have nowhere to go (every neighbour an obstacle, off the map,
  claimed, or the mover's cell). Pushes that still end with no escape are left to the
  environment, which blocks and counts them. A PIBT joint action passes the mask in any order.

Both come in two forms with the same bits: all positions at once from a given joint action
(:func:`parallel_claims`, teacher forcing; position j's claim is visible to k iff j < k) and one
position at a time from the decisions so far (:class:`StepClaims`, decoding). Everything is in
*position layout*; a padded position neither claims nor occupies a cell. The grid work is
O(N * window) gathers plus two ``[B, H*W]`` scatters per joint action, never O(N^2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from env.types import ACTION_DELTAS, NOOP, NUM_ACTIONS

FEATURES_PER_CELL = 1 + NUM_ACTIONS
"""Per window cell: "a predecessor claimed it" + one-hot action of a predecessor standing on it."""


@struct.dataclass
class Geometry:
    """The agents' cells and the map, the grid input of a bound or shielded decoder.

    ``positions [B, N, 2]`` int32 (row, col) in agent layout; ``obstacles [H, W]`` or
    ``[B, H, W]`` bool (True = blocked; one map for the whole batch or one per environment).
    For a trajectory (``SeparModel.evaluate_sequence*``) positions are ``[T, B, N, 2]``.
    """

    positions: jax.Array
    obstacles: jax.Array


def window_offsets(w: int) -> np.ndarray:
    """``[(2w+1)^2, 2]`` int32 (d_row, d_col) of the window cells, row-major."""
    r = np.arange(-w, w + 1)
    return np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2).astype(np.int32)


def num_window_features(w: int) -> int:
    """Length of :func:`window_features`' last axis for window radius ``w``."""
    return (2 * w + 1) ** 2 * FEATURES_PER_CELL


@struct.dataclass
class Layout:
    """Per joint action, once: cells, move targets, occupants and window cells (position layout)."""

    cell: jax.Array  # [B, N] int32 flat cell r * W + c of each position's agent
    targets: jax.Array  # [B, N, A] int32 flat cell each action leads to (own cell if invalid)
    valid: jax.Array  # [B, N, A] bool the map allows the move (NOOP always)
    occupant: jax.Array  # [B, H*W] int32 position standing on each cell, -1 if none
    window: jax.Array  # [B, N, K] int32 flat window cells (clipped into the map)
    inside: jax.Array  # [B, N, K] bool the window cell lies on the map

    @property
    def num_cells(self) -> int:
        return self.occupant.shape[-1]


def layout(positions_pos: jax.Array, obstacles: jax.Array, real_pos: jax.Array, w: int) -> Layout:
    """The :class:`Layout` of one joint action.

    Args:
      positions_pos: ``[B, N, 2]`` int32 agent cells in position layout.
      obstacles: ``[H, W]`` or ``[B, H, W]`` bool.
      real_pos: ``[B, N]`` bool, False for padded positions.
      w: window radius (static).
    """
    b, n = real_pos.shape
    h, wd = obstacles.shape[-2:]
    blocked = jnp.broadcast_to(obstacles, (b, h, wd)).reshape(b, h * wd)
    r, c = positions_pos[..., 0], positions_pos[..., 1]
    cell = (r * wd + c).astype(jnp.int32)

    def cells_at(offsets):
        rr = r[..., None] + offsets[:, 0]
        cc = c[..., None] + offsets[:, 1]
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < wd)
        return (jnp.clip(rr, 0, h - 1) * wd + jnp.clip(cc, 0, wd - 1)).astype(jnp.int32), inside

    rows = jnp.arange(b)[:, None, None]
    move_cells, move_inside = cells_at(jnp.asarray(ACTION_DELTAS))
    valid = move_inside & ~blocked[rows, move_cells]
    valid = valid.at[..., NOOP].set(True)
    targets = jnp.where(valid, move_cells, cell[..., None])
    positions = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))
    occupant = jnp.full((b, h * wd), -1, jnp.int32).at[
        jnp.arange(b)[:, None], jnp.where(real_pos, cell, h * wd)].set(positions, mode="drop")
    window, inside = cells_at(jnp.asarray(window_offsets(w)))
    return Layout(cell=cell, targets=targets, valid=valid, occupant=occupant, window=window,
                  inside=inside)


def _mask(valid, claimed, occ_next_is_me, trapped):
    """Shield mask from per-action facts ``[..., A]`` (see the module docstring)."""
    allowed = valid & ~claimed & ~occ_next_is_me & ~trapped.at[..., NOOP].set(False)
    free_move = jnp.any(allowed[..., 1:], axis=-1)
    # Staying is forbidden when a predecessor claimed my cell, unless nothing else is free.
    return allowed.at[..., NOOP].set(allowed[..., NOOP] | ~free_move)


def _gather_rows(x: jax.Array, index: jax.Array) -> jax.Array:
    """``x [B, N, A]``, ``index [B, ...]`` int (positions) -> ``[B, ..., A]``: row ``x[b, index]``."""
    b = x.shape[0]
    flat = index.reshape(b, -1)
    out = jnp.take_along_axis(x, flat[..., None], axis=1)
    return out.reshape(*index.shape, x.shape[-1])


def _features(claimed, pred_action):
    """``claimed [..., K]`` bool, ``pred_action [..., K]`` int32 (-1 none) -> ``[..., K*6]``."""
    onehot = jax.nn.one_hot(pred_action, NUM_ACTIONS, dtype=jnp.float32)  # -1 -> zeros
    feats = jnp.concatenate([claimed[..., None].astype(jnp.float32), onehot], axis=-1)
    return feats.reshape(*feats.shape[:-2], -1)


def parallel_claims(lay: Layout, actions_pos: jax.Array, real_pos: jax.Array
                    ) -> tuple[jax.Array, jax.Array]:
    """Window features and shield masks of every position, given the whole joint action.

    Args:
      lay: :func:`layout` of the joint action's state.
      actions_pos: ``[B, N]`` int actions in position layout (position k's entries only matter
        to positions after k).
      real_pos: ``[B, N]`` bool.
    Returns:
      ``(features [B, N, K*6] float32, allowed [B, N, A] bool)``, row k computed from the
      decisions of positions ``< k`` only.
    """
    b, n = real_pos.shape
    hw = lay.num_cells
    rows = jnp.arange(b)[:, None]
    k = jnp.arange(n, dtype=jnp.int32)[None, :]
    next_cell = jnp.take_along_axis(lay.targets, actions_pos[..., None].astype(jnp.int32), axis=-1)[..., 0]
    first_claim = jnp.full((b, hw), n, jnp.int32).at[rows, jnp.where(real_pos, next_cell, hw)].min(
        jnp.broadcast_to(k, (b, n)), mode="drop")
    decided_action = jnp.where(real_pos, actions_pos, -1).astype(jnp.int32)

    # Shield: facts about each action's target cell.
    t = lay.targets  # [B, N, A]
    claimed = first_claim[rows[..., None], t] < k[..., None]
    occ = lay.occupant[rows[..., None], t]
    occ_next = next_cell[rows[..., None], jnp.maximum(occ, 0)]
    swap = (occ >= 0) & (occ < k[..., None]) & (occ_next == lay.cell[..., None])
    # An undecided occupant (a later position) with no way out: its moves' cells all invalid,
    # claimed by a position before k, or k's own cell.
    occ_t = _gather_rows(lay.targets, jnp.maximum(occ, 0))[..., 1:]  # [B, N, A, 4]
    occ_v = _gather_rows(lay.valid, jnp.maximum(occ, 0))[..., 1:]
    escape = occ_v & (first_claim[rows[..., None, None], occ_t] >= k[..., None, None]) & (
        occ_t != lay.cell[..., None, None])
    trapped = (occ > k[..., None]) & ~jnp.any(escape, axis=-1)
    allowed = _mask(lay.valid, claimed, swap, trapped)

    # Window: claims and predecessor occupants' actions.
    win_claimed = lay.inside & (first_claim[rows[..., None], lay.window] < k[..., None])
    win_occ = lay.occupant[rows[..., None], lay.window]
    pred = lay.inside & (win_occ >= 0) & (win_occ < k[..., None])
    win_action = jnp.where(pred, decided_action[rows[..., None], jnp.maximum(win_occ, 0)], -1)
    return _features(win_claimed, win_action), allowed


@struct.dataclass
class StepClaims:
    """What autoregressive decoding knows of the decisions so far (carried by the scan)."""

    claimed: jax.Array  # [B, H*W] bool some decided position claimed the cell as its next
    next_cell: jax.Array  # [B, N] int32 decided positions' next cells, -1 if undecided
    action: jax.Array  # [B, N] int32 decided positions' actions, -1 if undecided

    @classmethod
    def empty(cls, batch: int, n: int, num_cells: int) -> "StepClaims":
        return cls(claimed=jnp.zeros((batch, num_cells), bool),
                   next_cell=jnp.full((batch, n), -1, jnp.int32),
                   action=jnp.full((batch, n), -1, jnp.int32))


def step_claims(lay: Layout, claims: StepClaims, pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Window features ``[B, K*6]`` and shield mask ``[B, A]`` of position ``pos`` (scalar int32),
    equal to row ``pos`` of :func:`parallel_claims`."""
    b = claims.claimed.shape[0]
    rows = jnp.arange(b)[:, None]
    take = lambda x: jax.lax.dynamic_index_in_dim(x, pos, axis=1, keepdims=False)
    t, cell = take(lay.targets), take(lay.cell)  # [B, A], [B]
    claimed = claims.claimed[rows, t]
    occ = lay.occupant[rows, t]
    occ_next = claims.next_cell[rows, jnp.maximum(occ, 0)]
    swap = (occ >= 0) & (occ_next == cell[:, None])
    occ_t = _gather_rows(lay.targets, jnp.maximum(occ, 0))[..., 1:]  # [B, A, 4]
    occ_v = _gather_rows(lay.valid, jnp.maximum(occ, 0))[..., 1:]
    escape = occ_v & ~claims.claimed[rows[..., None], occ_t] & (occ_t != cell[:, None, None])
    trapped = (occ >= 0) & (occ_next < 0) & (occ != pos) & ~jnp.any(escape, axis=-1)
    allowed = _mask(take(lay.valid), claimed, swap, trapped)
    window, inside = take(lay.window), take(lay.inside)
    win_claimed = inside & claims.claimed[rows, window]
    win_occ = lay.occupant[rows, window]
    win_action = jnp.where(inside & (win_occ >= 0), claims.action[rows, jnp.maximum(win_occ, 0)], -1)
    return _features(win_claimed, win_action), allowed


def record(lay: Layout, claims: StepClaims, pos: jax.Array, action: jax.Array, real: jax.Array
           ) -> StepClaims:
    """``claims`` after position ``pos`` chose ``action [B]`` (ignored where ``real [B]`` is False)."""
    b = action.shape[0]
    hw = lay.num_cells
    t = jax.lax.dynamic_index_in_dim(lay.targets, pos, axis=1, keepdims=False)  # [B, A]
    nxt = jnp.take_along_axis(t, action[:, None].astype(jnp.int32), axis=1)[:, 0]
    claimed = claims.claimed.at[jnp.arange(b), jnp.where(real, nxt, hw)].set(True, mode="drop")
    next_cell = jax.lax.dynamic_update_index_in_dim(
        claims.next_cell, jnp.where(real, nxt, -1)[:, None], pos, axis=1)
    act = jax.lax.dynamic_update_index_in_dim(
        claims.action, jnp.where(real, action, -1).astype(jnp.int32)[:, None], pos, axis=1)
    return StepClaims(claimed=claimed, next_cell=next_cell, action=act)
