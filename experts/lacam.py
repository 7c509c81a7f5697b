"""LaCAM (Okumura, AAAI 2023): a complete search over configurations, jittable and batched.

One call plans a whole one-shot MAPF instance (every agent from its start to its goal) on the
env's map and distance tables; ``jax.vmap`` plans a batch of instances (the 128 POGEMA mazes in
one call) as one natively batched search (see "Batching" below)::

    cfg = lacam.LaCAMConfig(max_nodes=4096, max_iterations=8192, max_length=128)
    result = lacam.solve(env.params, state.positions, state.goals, cfg)
    result.solved, result.length            # [] bool, [] int32 makespan in steps
    result.paths                             # [T + 1, N, 2] int32 (row, col) per step, T = max_length
    batch = jax.vmap(lacam.solve, in_axes=(0, 0, 0, None))(params, positions, goals, cfg)
    batch = lacam.solve_batch(params, positions, goals, cfg, time_budget_s=5.0)   # host deadline

The algorithm (LaCAM; the successor generator is LaCAM2/lacam3's PIBT with swap):

* A *high-level node* is a configuration Q (one cell per agent) with its parent, its depth g
  (steps from the start), the agents' priorities and a counter of the low-level nodes consumed.
  The open list is a stack (depth-first); the explored set maps configurations to nodes.
* Each iteration looks at the node on top of the stack. If Q is the goal configuration (every
  agent on its goal) the search ends and the plan is the chain of parents. If the node's
  low-level tree is exhausted (or, with a ``horizon``, the node is that deep) it is popped.
  Otherwise its next low-level node (a *constraint*: "agents order[0..d-1] go to these cells")
  is consumed and the successor generator — PIBT with those agents fixed — proposes the next
  configuration. A proposal with a vertex or swap conflict (inconsistent constraints, or PIBT's
  root call failing because a fixed agent holds its cell: LaCAM's "no configuration") is
  discarded. A new configuration becomes a node (parent = the top node) and is pushed. An
  explored one is discarded (the original LaCAM), except that when it was reached by a shorter
  path its node is rewired to the top node and pushed again (``rewire``, LaCAM*'s cost update
  restricted to that node), and with ``reinsert=True`` it is always pushed again (LaCAM*'s
  reinsertion). Measured on the 128 POGEMA mazes (``benchmarks/pogema_suite.py``) reinsertion
  *lowered* the success within 128 steps (N = 32: 0.49 against 0.59 without, plain PIBT
  successor), so it is off by default.
* With a ``horizon`` H (a plan must fit H steps, e.g. the episode) and ``bound`` (the default),
  a node is not expanded when its depth g plus h(Q) = max_i dist_i(Q_i) (the makespan still
  needed: admissible) exceeds H, and a successor with g + h > H is recorded but not pushed:
  LaCAM*'s pruning by f = g + h against the incumbent, with the bound H + 1 known before any
  solution. It cuts no node of a plan of <= H steps whose recorded depth is its true depth
  (a rewired ancestor leaves the descendants' recorded depth an upper bound).
* Restarts (``restart_after``, 10 by default): after that many consecutive expansions of the top
  node that pushed nothing, the start node is pushed again and the search dives anew from its
  next low-level successor, keeping the stack below and the explored set. Why: a depth-first
  dive that ends a few steps short of the goals at depth ~H (the mazes at N = 64: h = 2 at
  depth 126) otherwise spends the whole budget in that node's low-level tree, which has up to
  5^N entries; the new dive meets the old dive's configurations by shorter paths and rewires
  them, so the next plan is shorter (lacam3 restarts at random, with probability 0.1 when a
  proposal is known; ours is triggered by the stall and deterministic). Measured on the 128
  POGEMA mazes, 2,000 iterations, H = 128: N = 64 from 98 to 123 maps with a plan, N = 48 from
  115 to 128 (the bound alone: 98 at N = 64, unchanged). Restarts pop nothing, so
  completeness and ``NO_SOLUTION`` are unchanged.
* The successor generator (``swap=True``, the default) is lacam3's ``funcPIBT`` with the swap
  operation (Okumura, "Improving LaCAM for Scalable Eventually Optimal MAPF", IJCAI 2023;
  :mod:`experts.swap`): an agent whose best move needs it to pass a neighbour in a corridor
  tries its candidates in reverse and pulls that neighbour into its own cell. Plain PIBT
  (``swap=False``) livelocks in the mazes' corridors and LaCAM then needs thousands of nodes to
  get around it: with swap the N = 8 maze instances that plain-PIBT LaCAM failed within 8,000
  iterations take 24-33.
* Completeness: every node's low-level tree enumerates every combination of candidate cells,
  so a node is popped only after every successor configuration was proposed; without a horizon
  the search ends with ``NO_SOLUTION`` only when no goal configuration is reachable. A plan is
  never wrong: it is a chain of configurations each generated from its parent with no vertex
  or swap conflict (SPEC §3.4, checked on every proposal), and it ends with every agent on its
  goal. Rewiring keeps ``depth`` an upper bound of the chain's length (a node's recorded depth
  only decreases, and a child's is always above its parent's, so it never creates a cycle); the
  makespan is counted on the chain itself.

The low-level tree without queues. LaCAM's low-level search is breadth-first over a tree whose
depth-d children constrain agent ``order[d]`` to each of its candidate cells (its valid moves
and staying, b_d of them, in PIBT's candidate order). The configuration, and so the b_d, are
fixed per high-level node, so the k-th node of LaCAM's FIFO queue is decoded from k alone:
level d holds P_d = b_0 ... b_{d-1} nodes in lexicographic order of the choices (c_0, ...,
c_{d-1}) with c_0 most significant (a node's children are queued when it is dequeued, parents
in queue order), so with S_d = P_0 + ... + P_{d-1}, node k sits on the level d with
S_d <= k < S_{d+1} and its choices are the mixed-radix digits of r = k - S_d. Each high-level
node therefore needs a counter, not a queue, and its tree is exhausted when k = S_{N+1}. The
numpy reference (:mod:`experts.reference.lacam`) keeps LaCAM's real queue; the tests check the
two agree node for node.

Priorities and candidates (LaCAM's C++ rules, integer-packed as in :mod:`experts.pibt`):
* each agent has an *elapsed* counter, 0 at the start; a child node adds 1, or resets it to 0
  for an agent on its goal in the child configuration; ties are broken by a per-instance rank
  of the initial distance to the goal (farther first, then lower agent index first). The
  node's agent order is decreasing (elapsed, rank); it orders both PIBT's roots and the
  low-level tree's depths. (LaCAM's C++ code starts the priority at dist / N; we keep the
  distance as the tie-break only.)
* an agent's candidates are :func:`experts.pibt.candidate_keys` with the ``"path"`` tie-break
  for an agent with a goal at env time g (the node's depth at creation): closer moves in action order,
  then staying, then farther moves in the rotation order. The same keys order the low-level
  tree's children (LaCAM shuffles them; a fixed order keeps the search deterministic).

Budget. ``max_iterations`` bounds the loop and ``max_nodes`` the explored set (both static;
running out of either ends the search with ``BUDGET``); :func:`solve_batch` also takes a
host-side time budget and runs the search as chunks of iterations until it is spent. The plan
buffer holds ``max_length + 1`` configurations (static); a solution with a longer makespan is
reported ``TOO_LONG`` (not ``solved``) with its first ``max_length`` steps in ``paths``.

Batching. The search loop is written for B instances at once (flat ``[B * X]`` arrays updated by
scatters that drop the writes of finished instances, as :func:`experts.pibt._search_loop`), and
``jax.vmap`` of :func:`solve` is redirected to it by ``jax.custom_batching.custom_vmap``: a plain
vmap of a ``while_loop`` would select between the old and new value of every carried array
(the whole ``[B, max_nodes, N]`` explored set) at every iteration. One loop iteration does one
high-level step for every unfinished instance; the loop (and the inner PIBT loop) runs until the
slowest instance finishes, so a batch costs about its hardest instance's iterations.
The loop is one ``lax.while_loop`` over high-level iterations; the successor generator inside it
is PIBT's own ``while_loop`` (nested), and backtracking the plan is a third, after the search.

Memory per instance: ``max_nodes * N`` cells and priorities (int16 when the map has < 2**15
cells and ``max_nodes < 2**15``, else int32), ``4 * max_nodes`` hash slots (two int32 each:
open addressing, linear probing over a window of ``probe_window`` slots; a window with no free
slot ends the search with ``BUDGET``, which the load factor <= 1/4 makes vanishingly rare),
``max_iterations + 1`` stack entries.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from env.types import ACTION_DELTAS, NUM_ACTIONS, EnvParams
from experts import pibt
from experts.swap import free_neighbours, swap_partners, swap_search

RUNNING, SOLVED, NO_SOLUTION, BUDGET, TOO_LONG = 0, 1, 2, 3, 4
"""Values of ``LaCAMResult.status``: still searching (a chunk of :func:`solve_batch` ended),
a plan was found, the search space is exhausted (no plan exists), the iteration/node/time
budget ran out, a plan was found but its makespan exceeds ``max_length``."""

STATUS_NAMES = ("running", "solved", "no_solution", "budget", "too_long")

EMPTY = -1
"""An empty slot of the hash table (and the parent of the start node)."""

_CAP = 2**24
"""Saturation of the low-level tree's level sizes (float32 counts them exactly below it);
``max_iterations < _CAP`` keeps every counter below it."""


@dataclasses.dataclass(frozen=True)
class LaCAMConfig:
    """Static settings of the search (hashable: one compiled program per value and shape).

    Attributes:
      max_nodes: capacity of the explored set (high-level nodes, the start included).
      max_iterations: high-level iterations before the search gives up (``BUDGET``).
      max_length: T, steps of the plan buffer (``paths`` holds T + 1 configurations).
      reinsert: push an already explored configuration's node again (LaCAM*) instead of
        discarding the proposal (LaCAM).
      probe_window: hash-table slots inspected per lookup (linear probing).
      swap: PIBT with LaCAM2's swap operation as the successor generator (else plain PIBT).
      rewire: when an explored configuration is reached by a shorter path, make the top node
        its parent and push it again (LaCAM*'s cost update, for that node only).
      horizon: 0, or H > 0: a plan must fit H steps (e.g. the episode). With ``bound`` a node
        whose depth g plus its makespan lower bound h(Q) = max_i dist_i(Q_i) exceeds H is not
        expanded, and a successor with g + h > H is recorded but not pushed (LaCAM*'s
        ``f >= f_goal`` pruning with the bound H + 1 known before the first solution); without
        ``bound`` only nodes at depth >= H are not expanded. The search is then complete only
        up to that pruning, and an empty stack after a pruned node reports ``BUDGET``, not
        ``NO_SOLUTION``.
      bound: prune with g + h against the horizon (above); False: the depth-only rule.
      restart_after: 0, or S > 0: after S consecutive expansions of the top node that pushed
        nothing (every proposal known, in conflict or beyond the bound: the search is stuck
        in a corner of the configuration space), the start node is pushed again (a *restart*:
        a new dive from the start's next low-level successor; the stack below and the explored
        set are kept, so the new dive rewires the old nodes it reaches by a shorter path).
        Deterministic (lacam3 restarts at random), and completeness is unchanged (restarts
        pop nothing).
    """

    max_nodes: int = 8192
    max_iterations: int = 16384
    max_length: int = 256
    reinsert: bool = False
    probe_window: int = 16
    swap: bool = True
    rewire: bool = True
    horizon: int = 0
    bound: bool = True
    restart_after: int = 10

    def __post_init__(self):
        for name in ("max_nodes", "max_iterations", "max_length", "probe_window"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"LaCAMConfig.{name} must be a positive integer, got {value!r}")
        for name in ("horizon", "restart_after"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"LaCAMConfig.{name} must be an integer >= 0, got {value!r}")
        if self.max_iterations >= _CAP or self.max_nodes >= _CAP:
            raise ValueError(f"LaCAMConfig: max_iterations and max_nodes must be < {_CAP}")

    @property
    def table_size(self) -> int:
        """Slots of the hash table: the power of two >= 4 * max_nodes (load factor <= 1/4)."""
        return 1 << int(4 * self.max_nodes - 1).bit_length()


@struct.dataclass
class LaCAMResult:
    """The plan of one instance (add a leading axis for a batch).

    ``paths[t]`` is the configuration after t steps; after the makespan it repeats the goal
    configuration; when not solved it repeats the start (``TOO_LONG``: the plan's first T
    steps). Consecutive configurations differ by one move or stay per agent, with no vertex
    and no swap conflict.
    """

    paths: jax.Array  # [T + 1, N, 2] int32 (row, col)
    length: jax.Array  # [] int32 makespan in steps (0 unless SOLVED or TOO_LONG)
    solved: jax.Array  # [] bool status == SOLVED
    status: jax.Array  # [] int32 RUNNING / SOLVED / NO_SOLUTION / BUDGET / TOO_LONG
    nodes: jax.Array  # [] int32 high-level nodes created (the start included)
    iterations: jax.Array  # [] int32 high-level iterations run


@struct.dataclass
class Problem:
    """The instances of a batched search, flattened (every leaf has a leading ``[B]`` axis)."""

    dist: jax.Array  # [B, G * H * W] int32 distance of every cell to every goal-set entry
    blocked: jax.Array  # [B, H * W] bool obstacles
    starts: jax.Array  # [B, N] int32 flat start cells r * W + c
    goal_ids: jax.Array  # [B, N] int32 goal-set ids
    goals: jax.Array  # [B, N] int32 flat goal cells
    tiebreak: jax.Array  # [B, N] int32 rank of the initial distance (larger: higher priority)
    agent_of_rank: jax.Array  # [B, N] int32 inverse permutation of ``tiebreak``
    neighbours: jax.Array  # [B, H * W, 4] int32 free 4-neighbours (LEFT, RIGHT, UP, DOWN), NIL if none


@struct.dataclass
class SearchState:
    """The search's carry for B instances (flat arrays; X per instance gives ``[B * X]``)."""

    configs: jax.Array  # [B * M * N] cells of each node (int16 or int32)
    elapsed: jax.Array  # [B * M * N] priorities (elapsed counters) of each node
    parent: jax.Array  # [B * M] int32 parent node, EMPTY for the start
    depth: jax.Array  # [B * M] int32 steps from the start (an upper bound once rewired)
    birth: jax.Array  # [B * M] int32 depth at creation (the candidates' env time; never changes)
    counter: jax.Array  # [B * M] int32 low-level nodes consumed
    table_node: jax.Array  # [B * table_size] int32 node in the slot, EMPTY if none
    table_hash: jax.Array  # [B * table_size] int32 hash of that node's configuration
    stack: jax.Array  # [B * (max_iterations + 1)] int32 open stack of node ids
    sp: jax.Array  # [B] int32 stack size
    nodes: jax.Array  # [B] int32 nodes created
    iterations: jax.Array  # [B] int32 iterations run
    status: jax.Array  # [B] int32 RUNNING / SOLVED / NO_SOLUTION / BUDGET
    goal_node: jax.Array  # [B] int32 the goal configuration's node once SOLVED
    pruned: jax.Array  # [B] bool some node was not expanded because of the horizon
    stall: jax.Array  # [B] int32 expansions since the last push, pop or restart


# ----------------------------------------------------------------------------- per instance


def _storage_dtype(cells: int, config: LaCAMConfig):
    return jnp.int16 if cells < 2**15 and config.max_nodes < 2**15 else jnp.int32


def _hash_multipliers(n: int) -> np.ndarray:
    """``[N]`` odd uint32 multipliers of the configuration hash (fixed: a deterministic table)."""
    rng = np.random.default_rng(0x1ACA)
    return (rng.integers(0, 2**31, size=n, dtype=np.uint64) * 2 + 1).astype(np.uint32)


def config_hash(cells: jax.Array) -> jax.Array:
    """A 31-bit hash of configurations ``cells [..., N]`` (int32 flat cells): ``[...]`` int32.

    A weighted sum with odd per-agent multipliers, then murmur3's finaliser (so that the low
    bits, which pick the slot, depend on every agent)."""
    mult = jnp.asarray(_hash_multipliers(cells.shape[-1]))
    h = jnp.sum((cells.astype(jnp.uint32) + jnp.uint32(1)) * mult, axis=-1, dtype=jnp.uint32)
    h = (h ^ (h >> 16)) * jnp.uint32(0x85EBCA6B)
    h = (h ^ (h >> 13)) * jnp.uint32(0xC2B2AE35)
    h = h ^ (h >> 16)
    return (h >> 1).astype(jnp.int32)


def candidate_keys(dist: jax.Array, blocked: jax.Array, cells: jax.Array, goal_ids: jax.Array, t,
                   width: int) -> tuple[jax.Array, jax.Array]:
    """PIBT's candidate keys of agents with goals, for one configuration of one instance.

    Equal to :func:`experts.pibt.candidate_keys` (``tiebreak="path"``) for a state with these
    positions and goals at env time ``t`` (the tests check it), computed from flat cells with
    ``5 N`` gathers and no ``[H*W]`` work.

    Args:
      dist: ``[G * H * W]`` int32 distance tables; blocked: ``[H * W]`` bool obstacles.
      cells: ``[N]`` int32 flat cells; goal_ids: ``[N]`` int32 goal-set ids; t: [] int32 time.
      width: W (static).
    Returns:
      ``(keys [N, 5] int32 in action order, INVALID_KEY for a move off the map or into an
      obstacle; cand [N, 5] int32 the flat cell of each action)``.
    """
    hw = blocked.shape[0]
    height = hw // width
    n = cells.shape[0]
    deltas = jnp.asarray(ACTION_DELTAS)
    rows = (cells // width)[None] + deltas[:, :1]  # [5, N]
    cols = (cells % width)[None] + deltas[:, 1:]
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    flat = jnp.clip(rows, 0, height - 1) * width + jnp.clip(cols, 0, width - 1)
    valid = inside & ~blocked[flat]
    d = dist[goal_ids[None] * hw + flat]
    cls = jnp.clip(d - d[:1] + 1, 0, 2)  # 0 closer, 1 stay, 2 farther (a move changes d by 1)
    actions = jnp.arange(NUM_ACTIONS, dtype=jnp.int32)[:, None]
    offset = (jnp.arange(n, dtype=jnp.int32) + t) % 4
    rotation = jnp.where(actions == 0, pibt.STAY_RANK, (actions - 1 - offset[None]) % 4)
    rank = jnp.where(cls == 0, actions - 1, rotation)
    keys = jnp.where(valid, cls * pibt._CLASS_STRIDE + rank, pibt.INVALID_KEY).astype(jnp.int32)
    return keys.T, flat.astype(jnp.int32).T


def _instance(params: EnvParams, starts: jax.Array, goals: jax.Array) -> Problem:
    """One instance's :class:`Problem` leaves (no batch axis) from env params, ``starts [N, 2]``
    and goal-set ids ``goals [N]``."""
    if params.distances is None:
        raise ValueError("lacam needs the distance tables: build the Environment with distances=True")
    h, w = params.obstacles.shape
    n = starts.shape[0]
    goal_ids = goals.astype(jnp.int32)
    start_flat = (starts[:, 0] * w + starts[:, 1]).astype(jnp.int32)
    goal_cells = params.goal_cells[goal_ids]
    goal_flat = (goal_cells[:, 0] * w + goal_cells[:, 1]).astype(jnp.int32)
    dist = params.distances.reshape(-1).astype(jnp.int32)
    d0 = dist[goal_ids * (h * w) + start_flat]
    # Tie-break rank: farther from the goal first, then lower index (a stable sort of -d).
    by_priority = jnp.argsort(-d0, stable=True).astype(jnp.int32)  # highest priority first
    rank = jnp.zeros((n,), jnp.int32).at[by_priority].set(n - 1 - jnp.arange(n, dtype=jnp.int32))
    agent_of_rank = jnp.zeros((n,), jnp.int32).at[rank].set(jnp.arange(n, dtype=jnp.int32))
    return Problem(dist=dist, blocked=params.obstacles.reshape(-1), starts=start_flat, goal_ids=goal_ids,
                   goals=goal_flat, tiebreak=rank, agent_of_rank=agent_of_rank,
                   neighbours=free_neighbours(params.obstacles))


# ----------------------------------------------------------------------------- batched search


def _order(elapsed: jax.Array, prob: Problem) -> jax.Array:
    """``[B, N]`` agents by decreasing (elapsed, tie-break rank): one packed int32 sort."""
    n = elapsed.shape[1]
    bits = pibt.tiebreak_bits(n)
    packed = (jnp.minimum(elapsed, pibt.step_cap(n)) << bits) | prob.tiebreak
    ascending = jnp.sort(packed, axis=1)[:, ::-1] & ((1 << bits) - 1)
    return jnp.take_along_axis(prob.agent_of_rank, ascending, axis=1)


def _constraints(keys: jax.Array, cand: jax.Array, order: jax.Array, k: jax.Array):
    """The k-th low-level node of LaCAM's breadth-first constraint tree, decoded from k.

    Args:
      keys, cand: ``[B, N, 5]`` candidate keys and cells; order: ``[B, N]``; k: ``[B]`` int32.
    Returns:
      ``(fixed [B, N] int32 flat cell of each constrained agent, NIL for a free one;
      exhausted [B] bool: k is past the tree's last node)``.
    """
    b, n, _ = keys.shape
    valid = keys != pibt.INVALID_KEY
    branching = jnp.take_along_axis(jnp.sum(valid, axis=-1), order, axis=1)  # [B, N] b_d >= 1
    bf = branching.astype(jnp.float32)
    # P_d (level sizes, d = 0..N) and S_{d+1} (first index past level d), saturated at _CAP.
    level = jnp.minimum(jnp.concatenate([jnp.ones((b, 1), jnp.float32), jnp.cumprod(bf, axis=1)], axis=1), _CAP)
    end = jnp.minimum(jnp.cumsum(level, axis=1), _CAP).astype(jnp.int32)  # [B, N + 1]
    exhausted = k >= end[:, n]
    d = jnp.sum(end <= k[:, None], axis=1)  # the level of node k (N + 1 when exhausted)
    start = jnp.where(d > 0, jnp.take_along_axis(end, jnp.clip(d - 1, 0, n)[:, None], axis=1)[:, 0], 0)
    r = k - start
    # Digit e (agent order[e], e < d) is (r // prod_{e < j < d} b_j) mod b_e: suffix products of
    # the b_j below d (1 at and beyond d), saturated (r < _CAP, so a saturated divisor gives 0).
    depth = jnp.arange(n, dtype=jnp.int32)[None]
    below = jnp.where(depth < d[:, None], bf, 1.0)
    suffix = jnp.cumprod(below[:, ::-1], axis=1)[:, ::-1]  # prod_{j >= e}
    divisor = jnp.minimum(jnp.concatenate([suffix[:, 1:], jnp.ones((b, 1), jnp.float32)], axis=1), _CAP)
    digit = (r[:, None] // divisor.astype(jnp.int32)) % branching  # [B, N]
    # The digit-th candidate in trial order (ascending key; invalid keys sort last).
    trial = jnp.argsort(keys, axis=-1).astype(jnp.int32)  # [B, N, 5] actions
    agent_trial = jnp.take_along_axis(trial, order[..., None], axis=1)  # [B, N, 5] by depth
    agent_cand = jnp.take_along_axis(cand, order[..., None], axis=1)
    action = jnp.take_along_axis(agent_trial, digit[..., None], axis=2)[..., 0]
    cell = jnp.take_along_axis(agent_cand, action[..., None], axis=2)[..., 0]
    cell = jnp.where(depth < d[:, None], cell, pibt.NIL)
    fixed = jax.vmap(lambda o, c: jnp.full((n,), pibt.NIL, jnp.int32).at[o].set(c, unique_indices=True))(order, cell)
    return fixed, exhausted


def _successor(prob: Problem, cfg: jax.Array, keys: jax.Array, cand: jax.Array, order: jax.Array,
               fixed: jax.Array, width: int, swap: bool = False) -> tuple[jax.Array, jax.Array]:
    """PIBT with the fixed agents: ``(next cells [B, N], ok [B] no vertex or swap conflict)``."""
    b, n = cfg.shape
    hw = prob.blocked.shape[1]
    occupant = jax.vmap(lambda c: jnp.full((hw,), pibt.NIL, jnp.int32).at[c].set(jnp.arange(n, dtype=jnp.int32)))(cfg)
    if swap:
        partners = swap_partners(prob, cfg, keys, cand, occupant)
        nxt = swap_search(keys, cand, cfg, occupant, order, fixed, partners)
    else:
        last, _, _ = pibt._search_loop(keys, cfg, occupant, order, width, fixed=fixed)
        # ``last`` is the key taken (unique per agent) or _FAILED (the agent stays).
        taken = (keys == last[..., None]) & (last != pibt._FAILED)[..., None]
        nxt = jnp.where(last == pibt._FAILED, cfg, jnp.sum(jnp.where(taken, cand, 0), axis=-1))
    return nxt, conflict_free(cfg, nxt, occupant)


def conflict_free(cfg: jax.Array, nxt: jax.Array, occupant: jax.Array) -> jax.Array:
    """``[B]`` bool: the moves ``cfg [B, N] -> nxt [B, N]`` (flat cells) have no vertex and no swap
    conflict; ``occupant [B, H*W]`` is the agent on each cell of ``cfg`` (NIL if none)."""
    n = cfg.shape[1]
    # Vertex conflicts: equal neighbours after a sort. Swaps: my target's occupant moves onto me.
    srt = jnp.sort(nxt, axis=1)
    vertex = jnp.any(srt[:, 1:] == srt[:, :-1], axis=1)
    j = jnp.take_along_axis(occupant, nxt, axis=1)  # [B, N] agent standing on my target now
    back = jnp.take_along_axis(nxt, jnp.maximum(j, 0), axis=1)
    swap = jnp.any((j != pibt.NIL) & (j != jnp.arange(n)[None]) & (back == cfg), axis=1)
    return ~vertex & ~swap


def _init_state(prob: Problem, config: LaCAMConfig) -> SearchState:
    """The search with only the start node, explored and on the stack."""
    b, n = prob.starts.shape
    m, tb, s = config.max_nodes, config.table_size, config.max_iterations + 1
    dtype = _storage_dtype(prob.blocked.shape[1], config)
    env = jnp.arange(b, dtype=jnp.int32)
    configs = jnp.zeros((b, m, n), dtype).at[:, 0].set(prob.starts.astype(dtype)).reshape(-1)
    slot = config_hash(prob.starts) & (tb - 1)
    table_node = jnp.full((b, tb), EMPTY, jnp.int32).at[env, slot].set(0).reshape(-1)
    table_hash = jnp.zeros((b, tb), jnp.int32).at[env, slot].set(config_hash(prob.starts)).reshape(-1)
    return SearchState(
        configs=configs,
        elapsed=jnp.zeros((b * m * n,), dtype),
        parent=jnp.full((b * m,), EMPTY, jnp.int32),
        depth=jnp.zeros((b * m,), jnp.int32),
        birth=jnp.zeros((b * m,), jnp.int32),
        counter=jnp.zeros((b * m,), jnp.int32),
        table_node=table_node,
        table_hash=table_hash,
        stack=jnp.zeros((b * s,), jnp.int32),
        sp=jnp.ones((b,), jnp.int32),
        nodes=jnp.ones((b,), jnp.int32),
        iterations=jnp.zeros((b,), jnp.int32),
        status=jnp.full((b,), RUNNING, jnp.int32),
        goal_node=jnp.zeros((b,), jnp.int32),
        pruned=jnp.zeros((b,), bool),
        stall=jnp.zeros((b,), jnp.int32),
    )


def _drop(mask: jax.Array, index: jax.Array, size: int) -> jax.Array:
    """``index`` where ``mask``, else ``size`` (out of range: the scatter drops the write)."""
    return jnp.where(mask, index, size)


def _run(prob: Problem, state: SearchState, limit: jax.Array, config: LaCAMConfig, width: int) -> SearchState:
    """Runs the high-level loop until every instance finished or ``limit`` (a traced [] int32:
    iterations of this call) loop iterations have run."""
    b, n = prob.starts.shape
    m, tb, s, window = config.max_nodes, config.table_size, config.max_iterations + 1, config.probe_window
    dtype = state.configs.dtype
    env = jnp.arange(b, dtype=jnp.int32)
    agents = jnp.arange(n, dtype=jnp.int32)
    row = (env * (m * n))[:, None] + agents[None]  # [B, N] offsets of node 0's row
    probes = jnp.arange(window, dtype=jnp.int32)
    hw = prob.blocked.shape[1]
    horizon, bound = config.horizon, config.horizon > 0 and config.bound

    def lower_bound(cells):  # [B, N] flat cells -> [B] max_i dist_i: the makespan still needed
        return jnp.max(jnp.take_along_axis(prob.dist, prob.goal_ids * hw + cells, axis=1), axis=1)

    def cond(carry):
        st, done = carry
        return jnp.any(st.status == RUNNING) & (done < limit)

    def body(carry):
        st, done = carry
        run = st.status == RUNNING
        top = st.stack[env * s + jnp.maximum(st.sp - 1, 0)]
        node_row = row + (top * n)[:, None]
        cfg = st.configs[node_row].astype(jnp.int32)
        elapsed = st.elapsed[node_row].astype(jnp.int32)
        g = st.depth[env * m + top]
        born = st.birth[env * m + top]
        k = st.counter[env * m + top]

        at_goal = jnp.all(cfg == prob.goals, axis=1)
        keys, cand = jax.vmap(candidate_keys, in_axes=(0, 0, 0, 0, 0, None))(
            prob.dist, prob.blocked, cfg, prob.goal_ids, born, width)
        order = _order(elapsed, prob)
        fixed, exhausted = _constraints(keys, cand, order, k)
        solved = run & at_goal
        if bound:
            pruned = run & ~at_goal & (g + lower_bound(cfg) > horizon)
        elif horizon > 0:
            pruned = run & ~at_goal & (g >= horizon)
        else:
            pruned = jnp.zeros_like(run)
        pop = run & ~at_goal & (exhausted | pruned)
        if config.restart_after > 0:
            restart = run & ~at_goal & ~pop & (st.stall >= config.restart_after)
        else:
            restart = jnp.zeros_like(run)
        expand = run & ~at_goal & ~pop & ~restart
        # Instances that do not expand fix every agent in place: their PIBT search does no step.
        nxt, ok = _successor(prob, cfg, keys, cand, order, jnp.where(expand[:, None], fixed, cfg), width,
                             config.swap)
        ok = expand & ok

        # Explored-set lookup: the first window slot holding this configuration, or the first empty.
        h = config_hash(nxt)
        slots = env[:, None] * tb + ((h[:, None] + probes[None]) & (tb - 1))  # [B, P]
        t_node = st.table_node[slots]
        stored = st.configs[row[:, None, :] + (jnp.maximum(t_node, 0) * n)[..., None]].astype(jnp.int32)  # [B, P, N]
        match = (t_node != EMPTY) & (st.table_hash[slots] == h[:, None]) & jnp.all(stored == nxt[:, None], axis=-1)
        p_match = jnp.min(jnp.where(match, probes[None], window), axis=1)
        p_free = jnp.min(jnp.where(t_node == EMPTY, probes[None], window), axis=1)
        found = ok & (p_match < window)
        known = jnp.sum(jnp.where(probes[None] == p_match[:, None], t_node, 0), axis=1)
        free_slot = jnp.sum(jnp.where(probes[None] == p_free[:, None], slots, 0), axis=1)
        fresh = ok & ~found & (p_free < window) & (st.nodes < m)
        full = ok & ~found & ~fresh

        counter = st.counter.at[_drop(expand, env * m + top, b * m)].set(k + 1, mode="drop")
        new = st.nodes
        new_row = _drop(fresh[:, None], row + (new * n)[:, None], b * m * n)
        child_elapsed = jnp.where(nxt == prob.goals, 0, elapsed + 1)
        configs = st.configs.at[new_row].set(nxt.astype(dtype), mode="drop")
        elapsed_all = st.elapsed.at[new_row].set(child_elapsed.astype(dtype), mode="drop")
        new_at = _drop(fresh, env * m + new, b * m)
        parent = st.parent.at[new_at].set(top, mode="drop")
        # A shorter path to a known node: the top node becomes its parent (rewire).
        shorter = found & (g + 1 < st.depth[env * m + known]) if config.rewire else jnp.zeros_like(found)
        parent = parent.at[_drop(shorter, env * m + known, b * m)].set(top, mode="drop")
        depth = st.depth.at[new_at].set(g + 1, mode="drop")
        depth = depth.at[_drop(shorter, env * m + known, b * m)].set(g + 1, mode="drop")
        birth = st.birth.at[new_at].set(g + 1, mode="drop")
        table_node = st.table_node.at[_drop(fresh, free_slot, b * tb)].set(new, mode="drop")
        table_hash = st.table_hash.at[_drop(fresh, free_slot, b * tb)].set(h, mode="drop")
        nodes = st.nodes + fresh

        push = fresh | (found & config.reinsert) | shorter
        if bound:  # a successor that cannot reach the goals within the horizon is not pushed
            pushed_depth = jnp.where(fresh | shorter, g + 1, st.depth[env * m + known])
            late = push & (pushed_depth + lower_bound(nxt) > horizon)
            push, pruned = push & ~late, pruned | late
        stall = jnp.where(pop | restart | push, 0, st.stall + expand)
        sp = st.sp - pop
        pushed = jnp.where(restart, 0, jnp.where(fresh, new, known))
        push = push | restart
        stack = st.stack.at[_drop(push, env * s + sp, b * s)].set(pushed, mode="drop")
        sp = sp + push
        iterations = st.iterations + run
        status = jnp.where(solved, SOLVED, st.status)
        any_pruned = st.pruned | pruned
        status = jnp.where(pop & (sp == 0), jnp.where(any_pruned, BUDGET, NO_SOLUTION), status)
        status = jnp.where(full | ((status == RUNNING) & (iterations >= config.max_iterations)), BUDGET, status)
        st = SearchState(configs=configs, elapsed=elapsed_all, parent=parent, depth=depth, birth=birth,
                         counter=counter, table_node=table_node, table_hash=table_hash, stack=stack, sp=sp,
                         nodes=nodes, iterations=iterations, status=status,
                         goal_node=jnp.where(solved, top, st.goal_node), pruned=any_pruned, stall=stall)
        return st, done + 1

    state, _ = jax.lax.while_loop(cond, body, (state, jnp.int32(0)))
    return state


def _result(prob: Problem, state: SearchState, config: LaCAMConfig, width: int) -> LaCAMResult:
    """Backtracks the parents of each solved instance into ``[B, T + 1, N, 2]`` paths."""
    b, n = prob.starts.shape
    m, t_max = config.max_nodes, config.max_length
    env = jnp.arange(b, dtype=jnp.int32)
    row = (env * (m * n))[:, None] + jnp.arange(n, dtype=jnp.int32)[None]
    found = state.status == SOLVED

    # The plan's makespan: the goal node's chain of parents (rewiring leaves ``depth`` an upper bound).
    def count_cond(c):
        return jnp.any(c[0] != EMPTY)

    def count_body(c):
        node, count = c
        up = jnp.where(node != EMPTY, state.parent[env * m + jnp.maximum(node, 0)], EMPTY)
        return up, count + (up != EMPTY)

    start = jnp.where(found, state.goal_node, EMPTY)
    _, length = jax.lax.while_loop(count_cond, count_body, (start, jnp.zeros((b,), jnp.int32)))
    status = jnp.where(found & (length > t_max), TOO_LONG, state.status)
    goal_cfg = state.configs[row + (state.goal_node * n)[:, None]].astype(jnp.int32)
    fill = jnp.where(found[:, None], goal_cfg, prob.starts)
    paths = jnp.broadcast_to(fill[:, None], (b, t_max + 1, n)).reshape(-1)

    def cond(c):
        s, _, _ = c
        return s <= jnp.max(length)

    def body(c):
        s, node, paths = c
        t = length - s  # the depth of ``node``
        write = found & (t >= 0) & (t <= t_max) & (s <= length)
        cells = state.configs[row + (node * n)[:, None]].astype(jnp.int32)
        at = _drop(write[:, None], ((env * (t_max + 1) + t) * n)[:, None] + jnp.arange(n)[None], b * (t_max + 1) * n)
        paths = paths.at[at].set(cells, mode="drop")
        return s + 1, jnp.maximum(state.parent[env * m + node], 0), paths

    _, _, paths = jax.lax.while_loop(cond, body, (jnp.int32(0), state.goal_node, paths))
    paths = paths.reshape(b, t_max + 1, n)
    length = jnp.where(status == NO_SOLUTION, 0, length)
    return LaCAMResult(
        paths=jnp.stack([paths // width, paths % width], axis=-1).astype(jnp.int32),
        length=length.astype(jnp.int32),
        solved=status == SOLVED,
        status=status.astype(jnp.int32),
        nodes=state.nodes,
        iterations=state.iterations,
    )


def _solve_problem(prob: Problem, config: LaCAMConfig, width: int) -> LaCAMResult:
    state = _init_state(prob, config)
    state = _run(prob, state, jnp.int32(config.max_iterations), config, width)
    return _result(prob, state, config, width)


@functools.lru_cache(maxsize=None)
def _batched_solver(config: LaCAMConfig, width: int):
    """``f(prob: Problem [B]) -> LaCAMResult [B]`` whose vmap folds the new axis into B."""

    @jax.custom_batching.custom_vmap
    def solve_problem(prob):
        return _solve_problem(prob, config, width)

    @solve_problem.def_vmap
    def _rule(axis_size, in_batched, prob):
        prob = jax.tree.map(lambda x, bt: x if bt else jnp.broadcast_to(x, (axis_size, *x.shape)), prob, in_batched[0])
        b = prob.starts.shape[1]
        flat = jax.tree.map(lambda x: x.reshape(axis_size * b, *x.shape[2:]), prob)
        out = solve_problem(flat)
        return jax.tree.map(lambda x: x.reshape(axis_size, b, *x.shape[1:]), out), jax.tree.map(lambda _: True, out)

    return solve_problem


def solve(params: EnvParams, starts: jax.Array, goals: jax.Array, config: LaCAMConfig = LaCAMConfig()) -> LaCAMResult:
    """LaCAM on one instance: a conflict-free plan from ``starts`` to ``goals``, or none.

    Pure and jittable; ``jax.vmap(solve, in_axes=(0 or None, 0, 0, None))`` solves a batch of
    instances as one batched search (see "Batching" in the module docstring).

    Args:
      params: the env's :class:`EnvParams` (needs ``distances``; ``obstacles [H, W]``).
      starts: ``[N, 2]`` int32 (row, col) start cells (distinct, free).
      goals: ``[N]`` int32 goal-set ids (indices into ``params.goal_cells``, distinct cells).
      config: :class:`LaCAMConfig` (static).
    Returns:
      :class:`LaCAMResult` with ``paths [max_length + 1, N, 2]``.
    """
    width = params.obstacles.shape[1]
    prob = jax.tree.map(lambda x: x[None], _instance(params, starts, goals))
    return jax.tree.map(lambda x: x[0], _batched_solver(config, width)(prob))


def solve_state(params: EnvParams, state, config: LaCAMConfig = LaCAMConfig()) -> LaCAMResult:
    """:func:`solve` from an env state: its ``positions [N, 2]`` to its current ``goals [N]``."""
    return solve(params, state.positions, state.goals, config)


@functools.lru_cache(maxsize=None)
def _chunk_programs(config: LaCAMConfig, width: int, params_batched: bool):
    axis = 0 if params_batched else None
    prepare = jax.jit(jax.vmap(_instance, in_axes=(axis, 0, 0)))
    start = jax.jit(lambda prob: _init_state(prob, config))
    step = jax.jit(lambda prob, st, limit: _run(prob, st, limit, config, width))
    finish = jax.jit(lambda prob, st: _result(prob, st, config, width))
    return prepare, start, step, finish


def solve_batch(params: EnvParams, starts: jax.Array, goals: jax.Array, config: LaCAMConfig = LaCAMConfig(),
                time_budget_s: Optional[float] = None, chunk_iterations: int = 256,
                params_batched: bool = True) -> LaCAMResult:
    """LaCAM on B instances with a host-side time budget (not jittable: a host loop).

    Runs the batched search as jitted chunks of ``chunk_iterations`` iterations until every
    instance finished, ``config.max_iterations`` ran, or ``time_budget_s`` seconds of wall
    clock passed (checked between chunks, so it may be overrun by one chunk); instances still
    running then are reported ``BUDGET``. Without a time budget the result equals
    ``jax.vmap(solve)``'s.

    Args:
      params: ``EnvParams`` with a leading ``[B]`` axis (``params_batched``) or one map for all.
      starts: ``[B, N, 2]`` int32; goals: ``[B, N]`` int32 goal-set ids.
      config: :class:`LaCAMConfig`; time_budget_s: seconds, or None for no deadline.
      chunk_iterations: iterations per jitted call (one compiled program for all chunks).
    Returns:
      :class:`LaCAMResult` with a leading ``[B]`` axis.
    """
    width = params.obstacles.shape[-1]
    prepare, start, step, finish = _chunk_programs(config, width, params_batched)
    prob = prepare(params, jnp.asarray(starts), jnp.asarray(goals))
    state = start(prob)
    deadline = None if time_budget_s is None else time.perf_counter() + float(time_budget_s)
    limit = jnp.int32(max(1, int(chunk_iterations)))
    while True:
        state = step(prob, state, limit)
        status = np.asarray(state.status)
        if not (status == RUNNING).any():
            break
        if deadline is not None and time.perf_counter() >= deadline:
            state = state.replace(status=jnp.where(state.status == RUNNING, BUDGET, state.status))
            break
    return finish(prob, state)


# ----------------------------------------------------------------------------- plans as actions


def plan_actions(paths: jax.Array, t: jax.Array) -> jax.Array:
    """The env actions ``[N]`` int32 that move ``paths[t]`` to ``paths[t + 1]`` (``paths [T + 1, N, 2]``;
    NOOP at and beyond the last configuration)."""
    last = paths.shape[0] - 1
    here = paths[jnp.clip(t, 0, last)]
    nxt = paths[jnp.clip(t + 1, 0, last)]
    delta = nxt - here  # [N, 2]
    match = jnp.all(delta[:, None, :] == jnp.asarray(ACTION_DELTAS)[None], axis=-1)  # [N, 5]
    return jnp.argmax(match, axis=-1).astype(jnp.int32)
