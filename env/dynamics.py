"""Joint-move resolution: from desired actions to collision-free next positions (SPEC §3.4).

``stay`` (default):
  1. a NOOP, or a move into an obstacle or off the map, stays;
  2. both agents of a swap stay;
  3. repeat until nothing changes: every mover whose next cell is also the next cell of another
     agent (mover or stayer) stays. Equivalently: movers sharing a target all stay, then a
     mover whose target holds an agent that stays, stays too (repeated).
``pogema_soft`` (POGEMA's ``soft``, restated in shared/maps/README.md):
  1.–2. as above;
  3. among several movers into one cell the lowest index keeps its move, the others stay;
  4. repeat until nothing changes: a mover whose target holds an agent that stays, stays too.

In both, following into a cell its occupant leaves and rotations of three or more agents are
allowed, and the result never puts two agents in one cell nor swaps two agents.

Both are computed order-independently (:func:`resolve_moves`: two scatters over the ``H*W``
grid, a few gathers, pointer doubling for the chains; vmappable). Gathers dominate on CPU, so
arithmetic replaces table lookups where it can and one gather answers "obstacle? occupant?".
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from env.types import DOWN, LEFT, NOOP, RIGHT, UP

_OBSTACLE = -2
_EMPTY = -1


def _settle_chains(moving: jax.Array, occupant: jax.Array) -> jax.Array:
    """The fixed point "a mover whose target holds an agent that stays, stays too".

    After step 3 every cell is the target of at most one mover, so "i waits on the occupant of
    its target" is a graph of in-degree <= 1: chains, each ending at a stayer (the whole chain
    stays) or at an empty cell (it moves), and cycles (rotations: they move). Pointer doubling
    finds each chain's end with gathers only, stopping when no pointer moves (at most
    ceil(log2 N) rounds).

    Args:
      moving: ``[N]`` bool movers after steps 1-3.
      occupant: ``[N]`` int32 agent standing on each agent's target, -1 if none.
    Returns:
      ``[N]`` bool agents that move.
    """
    n = moving.shape[0]
    rounds = max(1, (n - 1).bit_length())
    waits = moving & (occupant >= 0)
    pointer = jnp.where(waits, occupant, jnp.arange(n, dtype=jnp.int32))  # terminals: self

    def double(carry):
        pointer, _, k = carry
        nxt = pointer[pointer]
        return nxt, jnp.any(nxt != pointer), k + 1

    pointer, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < rounds), double, (pointer, jnp.array(True), 0))
    # 0: the chain ends at a stayer, 1: at an empty cell, 2: still inside a chain (a cycle).
    code = jnp.where(waits, 2, moving.astype(jnp.int32))
    return moving & (code[pointer] != 0)


def resolve_moves(
    positions: jax.Array, actions: jax.Array, obstacles: jax.Array, rule: str = "stay"
) -> tuple[jax.Array, jax.Array]:
    """Applies a joint action under a collision rule.

    Args:
      positions: ``[N, 2]`` int32 current cells (distinct, free).
      actions: ``[N]`` int in the env encoding (0 NOOP, 1 LEFT, 2 RIGHT, 3 UP, 4 DOWN).
      obstacles: ``[H, W]`` bool.
      rule: ``"stay"`` or ``"pogema_soft"`` (static).
    Returns:
      ``(next_positions [N, 2] int32, blocked [N] bool)``; ``blocked`` marks agents that asked to
      move and were kept in place.
    """
    if rule not in ("stay", "pogema_soft"):
        raise ValueError(f"unknown collision rule {rule!r}")
    h, w = obstacles.shape
    n = positions.shape[0]
    agent_ids = jnp.arange(n, dtype=jnp.int32)
    actions = jnp.clip(actions.astype(jnp.int32), 0, 4)
    d_row = (actions == DOWN).astype(jnp.int32) - (actions == UP).astype(jnp.int32)
    d_col = (actions == RIGHT).astype(jnp.int32) - (actions == LEFT).astype(jnp.int32)
    target = positions + jnp.stack([d_row, d_col], axis=-1)
    inside = (target[:, 0] >= 0) & (target[:, 0] < h) & (target[:, 1] >= 0) & (target[:, 1] < w)
    target = jnp.where(inside[:, None], target, positions)
    here = positions[:, 0] * w + positions[:, 1]
    there = target[:, 0] * w + target[:, 1]
    wants_move = actions != NOOP

    # One grid answers "obstacle?" and "who stands there?" in a single gather.
    cells = jnp.where(obstacles.reshape(-1), _OBSTACLE, _EMPTY).astype(jnp.int32).at[here].set(agent_ids)
    other = cells[there]
    moving = wants_move & inside & (other != _OBSTACLE)

    # Swaps are decided once: stopping an agent never creates a new swap. The occupant of my
    # target swaps with me iff it moves the opposite way (LEFT<->RIGHT, UP<->DOWN), so one
    # gather of the movers' actions answers "moving" and "toward me" together.
    opposite = jnp.where(actions == NOOP, NOOP, actions + jnp.where(actions % 2 == 1, 1, -1))
    move_code = jnp.where(moving, actions, NOOP)
    other_code = jnp.where(other >= 0, move_code[jnp.maximum(other, 0)], NOOP)
    moving = moving & (other_code != opposite)

    # Step 3 (the rules differ only here): several movers into one cell.
    spill = jnp.where(moving, there, h * w)  # non-movers scatter out of range (dropped)
    if rule == "pogema_soft":
        lowest = jnp.full((h * w,), n, jnp.int32).at[spill].min(agent_ids, mode="drop")
        moving = moving & (lowest[there] == agent_ids)
    else:
        movers_in = jnp.zeros((h * w,), jnp.int32).at[spill].add(1, mode="drop")
        moving = moving & (movers_in[there] == 1)

    moving = _settle_chains(moving, other)
    next_positions = jnp.where(moving[:, None], target, positions)
    return next_positions.astype(jnp.int32), wants_move & ~moving
