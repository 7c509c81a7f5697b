"""PIBT with lacam3's swap operation as a one-step planner: a MAPD / lifelong baseline that does
not gridlock where plain PIBT does.

Plain PIBT (:mod:`experts.pibt`, pypibt's ``funcPIBT``) never lets two agents pass each other in
a one-cell corridor, and in MAPD on the warehouse maps that freezes it: the drop-off stations
are dead-end cells on the map's border, an agent that has just delivered there can leave only
through the cell of the next agent coming to deliver, and that agent (dropping, so of higher
priority) neither backs off nor can push it anywhere. Queues build behind both; on
``warehouse_small`` with 32 agents every agent waits from about step 800 on (0 goals per step,
0 blocked moves). This planner is what one compares a learned MAPD policy with instead.

The swap operation (Okumura, "Improving LaCAM for Scalable Eventually Optimal Multi-Agent
Pathfinding", IJCAI 2023; lacam3's ``funcPIBT``): when agent i's best move is onto the cell of
agent j and j has to get past i (lacam3's ``is_swap_required``: walking the corridor from the
pair, neither can reach a branch to let the other by) while a branch exists behind i
(``is_swap_possible``), i tries its candidates in reverse order -- it backs away -- and pulls j
into its own cell; the pair walks back to the branch, where they pass. The corridor walks and
the search are :mod:`experts.swap`'s (:func:`experts.swap.swap_partners`,
:func:`experts.swap.swap_search`), shared with LaCAM's successor generator; this module builds
their inputs from an env state:

* PIBT's own priority order and candidate keys (:func:`experts.pibt.priority_order`,
  :func:`experts.pibt.candidate_keys` with ``tiebreak="path"``), so every decision that is not a
  swap is plain PIBT's (the tests check: without a corridor to swap in, the same actions);
* the free 4-neighbours of every cell, in action order (LEFT, RIGHT, UP, DOWN);
* the distance tables with one extra all-zero table for agents without a goal (MAPD's idle
  agents): an idle agent never needs to get past anyone, so no swap is "required" for it, and
  it is still pushed aside as in plain PIBT.

The joint action has no vertex or swap conflict: where the search's plan would have one (not
seen in the tests, but the search does not promise it) the step falls back to plain PIBT's plan,
which never does. Pure and jittable; ``jax.vmap(plan)`` plans a batch of environments.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from env.types import ACTION_DELTAS, EnvParams, EnvState
from experts import lacam, pibt, swap


def _inputs(params: EnvParams, state: EnvState, expert_state: pibt.PIBTState, tiebreak: str = "path"):
    """``(prob, keys [1, N, 5], cand [1, N, 5], here [1, N], occupant [1, H*W], order [1, N], W)``:
    the swap search's inputs for one environment; keys, here, occupant and order are plain PIBT's
    own search inputs (:func:`experts.pibt._search_inputs`), so its fallback plan reuses them."""
    if params.distances is None:
        raise ValueError("pibt_swap needs the distance tables: build the Environment with distances=True")
    (keys, here, occupant, order), w = pibt._search_inputs(params, state, expert_state, tiebreak)
    g, h, _ = params.distances.shape
    deltas = jnp.asarray(ACTION_DELTAS)  # [5, 2]
    rows = jnp.clip(state.positions[:, None, 0] + deltas[None, :, 0], 0, h - 1)
    cols = jnp.clip(state.positions[:, None, 1] + deltas[None, :, 1], 0, w - 1)
    cand = (rows * w + cols).astype(jnp.int32)  # [N, 5]; off-map moves have INVALID_KEY
    has_goal = state.goals >= 0
    goal_ids = jnp.where(has_goal, state.goals, g).astype(jnp.int32)  # g: the all-zero table
    cells = params.goal_cells[jnp.maximum(state.goals, 0)]
    goals = jnp.where(has_goal, cells[:, 0] * w + cells[:, 1], pibt.NIL).astype(jnp.int32)
    dist = jnp.concatenate([params.distances.reshape(-1).astype(jnp.int32), jnp.zeros((h * w,), jnp.int32)])
    n = state.positions.shape[0]
    prob = lacam.Problem(dist=dist[None], blocked=params.obstacles.reshape(1, -1), starts=here,
                         goal_ids=goal_ids[None], goals=goals[None], tiebreak=jnp.zeros((1, n), jnp.int32),
                         agent_of_rank=jnp.zeros((1, n), jnp.int32),
                         neighbours=swap.free_neighbours(params.obstacles)[None])
    return prob, keys, cand[None], here, occupant, order, w


def partners(prob, keys, cand, here, occupant) -> tuple[jax.Array, jax.Array]:
    """lacam3's swap partners (:func:`experts.swap.swap_partners`, ``([1, N], [1, N])`` int32
    agent or NIL), less the pairs heading for the same cell: lacam3 assumes distinct goals, and
    two MAPD agents bound for one pickup or station would pull each other back and forth (the
    tests' warehouse_tiny livelock), while neither needs to get past the other."""
    ab, c = swap.swap_partners(prob, here, keys, cand, occupant)
    goal = prob.goals[0]
    same = lambda other: (other != pibt.NIL) & (goal[jnp.maximum(other, 0)] == goal[None])
    return jnp.where(same(ab), pibt.NIL, ab), jnp.where(same(c), pibt.NIL, c)


def _search(prob, keys, cand, here, occupant, order) -> tuple[jax.Array, jax.Array]:
    fixed = jnp.full(here.shape, pibt.NIL, jnp.int32)
    nxt = swap.swap_search(keys, cand, here, occupant, order, fixed, partners(prob, keys, cand, here, occupant))
    return nxt[0], lacam.conflict_free(here, nxt, occupant)[0]


def next_cells(params: EnvParams, state: EnvState, expert_state: pibt.PIBTState) -> tuple[jax.Array, jax.Array]:
    """The swap search's plan for one environment: ``(next flat cells [N] int32, ok [] bool)``,
    ``ok`` False where the plan has a vertex or swap conflict (:func:`plan` then uses plain PIBT)."""
    return _search(*_inputs(params, state, expert_state)[:-1])


def plan(params: EnvParams, state: EnvState, expert_state: pibt.PIBTState,
         tiebreak: str = "path") -> tuple[jax.Array, pibt.PIBTState]:
    """One step of PIBT with swap: a conflict-free joint action for one environment.

    Args:
      params: the env's :class:`EnvParams` (needs ``distances``); state: :class:`EnvState` of one
        environment; expert_state: :class:`experts.pibt.PIBTState` (the tie-breaks, from
        :func:`experts.pibt.init`); tiebreak: ``"path"``, or :data:`experts.pibt.GUIDED` for a
        table of non-unit costs (a guidance graph; the swap rules only compare costs).
    Returns:
      ``(actions [N] int32 in the env encoding, expert_state)`` (unchanged, as :func:`experts.pibt.plan`).
    """
    prob, keys, cand, here, occupant, order, w = _inputs(params, state, expert_state, tiebreak)
    nxt, ok = _search(prob, keys, cand, here, occupant, order)
    hit = (cand[0] == nxt[:, None]) & (keys[0] != pibt.INVALID_KEY)  # [N, 5]; staying is action 0
    actions = jnp.argmax(hit, axis=1).astype(jnp.int32)
    last, _ = pibt._search(keys, here, occupant, order, jnp.int32(w))  # plain PIBT, same inputs
    fallback = pibt._actions_of(last[0], state, tiebreak)
    return jnp.where(ok, actions, fallback), expert_state
