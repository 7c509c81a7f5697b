"""PIBT (Priority Inheritance with Backtracking, Okumura et al.) as a jittable one-step planner.

One call plans one joint action for every agent of one environment from the env's own state
and distance tables (SPEC §4); ``jax.vmap`` plans a batch of environments. It is the BC
teacher (labels for any visited state, inside the training program) and a baseline::

    expert = pibt.init(jax.random.key(0), env.num_agents)
    actions, expert = pibt.plan(env.params, state, expert)        # actions [N], env encoding
    state, reward, done, info = env.step(key, state, actions)
    actions, commit_order, expert = pibt.plan_with_order(env.params, state, expert)  # + [N] agents

The algorithm is Kei18/pypibt's ``funcPIBT`` with the recursion replaced by an explicit stack in
one ``lax.while_loop`` (:func:`_search_loop`). Every choice pypibt leaves to a random number
generator is fixed deterministically, so that the numpy reference :mod:`experts.reference.pibt`
reproduces it action for action: the priorities (:func:`priority_order`), the order in which
an agent tries its candidates (:func:`candidate_keys`) and the commit order
(:func:`plan_with_order`). The joint action has no vertex conflict (one reservation per cell)
and no swap (pypibt's edge check), so the env executes it without a blocked move under both
collision rules.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from env.types import ACTION_DELTAS, DROPPING, IDLE, NOOP, NUM_ACTIONS, EnvParams, EnvState

NIL = -1
"""Empty slot of the reservation arrays."""

STAY_RANK = 4
"""Rotation rank of staying (after the four moves)."""

INVALID_KEY = 63
"""Candidate key of a move into an obstacle or off the map (above every valid key, <= 43)."""

TIEBREAKS = ("path", "rotation")
"""The tie-break rules of the static ``tiebreak`` argument (see :func:`candidate_keys`); the first
is the default. :data:`GUIDED` is also accepted: ``"path"``'s order on a table of non-unit costs."""

GUIDED = "guided"

# Candidate key = class * 5 + rank (rank: the tie-break within the class, see candidate_keys).
# Goal classes: 0 closer, 1 stay, 2 farther. Idle: staying is class 0 (key STAY_RANK); a move is
# class 1 + 4 * (someone's goal) + 2 * (task cell) + (occupied).
_CLASS_STRIDE = 5


@struct.dataclass
class PIBTState:
    """Per-episode state of the expert (add a leading axis for a batch).

    ``tiebreak`` is N times the fractional part of each agent's priority, fixed for the episode
    (pypibt keeps it when it resets the integer part on arrival). A larger tie-break wins.
    """

    tiebreak: jax.Array  # [N] int32, a permutation of 0..N-1


def init(key: jax.Array, num_agents: int) -> PIBTState:
    """The expert state of a fresh episode.

    Args:
      key: PRNG key (draws the tie-break permutation).
      num_agents: N (static).
    Returns:
      :class:`PIBTState` with ``tiebreak [N]`` int32.
    """
    return PIBTState(tiebreak=jax.random.permutation(key, num_agents).astype(jnp.int32))


def init_batch(keys: jax.Array, num_agents: int) -> PIBTState:
    """:func:`init` of B episodes: tie-breaks ``[B, N]`` from ``keys [B]``."""
    return jax.vmap(init, in_axes=(0, None))(keys, num_agents)


def tiebreak_bits(num_agents: int) -> int:
    """Bits of the tie-break in the packed priority key: ``ceil(log2 N)`` (0 for one agent)."""
    return max(int(num_agents - 1).bit_length(), 0)


def step_cap(num_agents: int) -> int:
    """Largest ``steps_since_goal`` the packed priority key distinguishes (:func:`priority_order`):
    ``2**(29 - ceil(log2 N)) - 1`` (2**20 - 1 for 512 agents, 8191 for 65536)."""
    return 2 ** (29 - tiebreak_bits(num_agents)) - 1


def on_goal(params: EnvParams, state: EnvState) -> jax.Array:
    """``[N]`` bool: the agent has a goal and stands on it."""
    cells = params.goal_cells[jnp.maximum(state.goals, 0)]
    return (state.goals >= 0) & jnp.all(state.positions == cells, axis=-1)


def priority_order(params: EnvParams, state: EnvState, expert_state: PIBTState) -> jax.Array:
    """The agents from highest to lowest priority.

    Ranked lexicographically by working state (DROPPING, every agent in ``mapf``/``lmapf``,
    before PICKING before IDLE), then ``state.steps_since_goal`` (0 for an agent on its goal,
    as pypibt resets the priority there), then ``expert_state.tiebreak`` (larger first, like
    pypibt's fractional initial priority). The three are packed into one int32 key per agent
    (2 bits phase, the steps, ``ceil(log2 N)`` bits of tie-break) and sorted as one array, so
    steps are capped at :func:`step_cap`. Also usable as the policy's decoding order (SPEC §5).

    Args:
      params: map constants; state: env state of one environment; expert_state: tie-breaks.
    Returns:
      ``[N]`` int32 agent ids, highest priority first.
    """
    n = state.positions.shape[0]
    bits = tiebreak_bits(n)
    steps = jnp.where(on_goal(params, state), 0, state.steps_since_goal)
    steps = jnp.clip(steps, 0, step_cap(n))
    # The phases are ordered IDLE 0 < PICKING 1 < DROPPING 2, which is the class order wanted.
    phase_class = jnp.clip(state.phases, IDLE, DROPPING)
    key = (((phase_class << (29 - bits)) | steps) << bits) | expert_state.tiebreak
    ascending = jnp.sort(key)  # unique keys: the tie-break field identifies the agent
    agent_of_rank = jnp.zeros((n,), jnp.int32).at[expert_state.tiebreak].set(jnp.arange(n, dtype=jnp.int32))
    return agent_of_rank[ascending[::-1] & ((1 << bits) - 1)]


def candidate_keys(params: EnvParams, state: EnvState, tiebreak: str = "path") -> jax.Array:
    """Every agent's candidate keys, in action order.

    PIBT tries an agent's 4 moves and staying in ascending key order ``(class, rank)``:

    * agent with a goal: the class is the move's change of BFS distance to the goal (closer,
      stay, farther: on the bipartite grid a move changes it by exactly ±1);
    * IDLE agent (goal -1): staying first; when pushed, its moves are ordered by ``(cell is
      some agent's current goal, cell is a goal-set cell, cell is occupied now)``: it steps
      aside rather than onto the pusher's goal, keeps task cells free and prefers empty cells.

    The *rotation rank* of move ``a`` (1..4) for agent ``i`` at env time ``t`` is
    ``(a - 1 - (i + t)) mod 4``, staying 4: a deterministic stand-in for pypibt's random
    shuffle (one fixed order would invite symmetric livelocks). ``tiebreak="rotation"`` uses it
    in every class; ``"path"`` ranks the *closer* moves by action index (``a - 1``), the
    tie-break of :func:`env.paths.shortest_path_action`, so an unobstructed agent moves as the
    observation's path channel predicts. Keys are small and unique per agent, so the search
    never sorts: each try takes the acceptable candidate with the smallest key above the last.

    Args:
      params: map constants with ``distances [G, H, W]``; state: env state of one environment.
      tiebreak: ``"path"``, ``"rotation"`` or ``"guided"`` (static): ``"guided"`` orders an
        agent's candidates by the distances themselves, for tables of non-unit costs (a guidance
        graph, :mod:`experts.guidance`), and equals ``"path"`` on unit costs.
    Returns:
      ``[N, 5]`` int32: ``[i, a]`` the key of action ``a`` for agent ``i``, or
      :data:`INVALID_KEY` for a move into an obstacle or off the map.
    """
    return _candidate_keys(params, state, _occupant(params, state), _check_tiebreak(tiebreak))


def candidates(params: EnvParams, state: EnvState, tiebreak: str = "path") -> tuple[jax.Array, jax.Array]:
    """Every agent's candidate actions in the order PIBT tries them (for inspection and tests).

    Args:
      params, state: as :func:`candidate_keys`; tiebreak: ``"path"`` or ``"rotation"`` (static).
    Returns:
      ``(actions [N, 5] int32 env encoding, valid [N, 5] bool)``, in trial order; invalid
      candidates come last.
    """
    keys = candidate_keys(params, state, tiebreak)
    order = jnp.argsort(keys, axis=1, stable=True).astype(jnp.int32)
    return order, jnp.take_along_axis(keys, order, axis=1) != INVALID_KEY


def _check_tiebreak(tiebreak: str) -> str:
    if tiebreak not in TIEBREAKS + (GUIDED,):
        raise ValueError(f"unknown PIBT tiebreak {tiebreak!r} (one of {', '.join(TIEBREAKS + (GUIDED,))})")
    return tiebreak


def _occupant(params: EnvParams, state: EnvState) -> jax.Array:
    """``[H*W]`` int32 agent standing on each cell, ``NIL`` where none."""
    h, w = params.obstacles.shape
    n = state.positions.shape[0]
    here = state.positions[:, 0] * w + state.positions[:, 1]
    return jnp.full((h * w,), NIL, jnp.int32).at[here].set(jnp.arange(n, dtype=jnp.int32))


def _candidate_keys(params: EnvParams, state: EnvState, occupant: jax.Array, tiebreak: str) -> jax.Array:
    # Computed candidate-major ([5, N]): with the agent axis minor the elementwise work
    # vectorises (an [N, 5] layout, minor axis 5, is much slower on CPU). Transposed at the end.
    if params.distances is None:
        raise ValueError("pibt needs the distance tables: build the Environment with distances=True")
    h, w = params.obstacles.shape
    n = state.positions.shape[0]
    deltas = jnp.asarray(ACTION_DELTAS)  # [5, 2]
    rows = state.positions[None, :, 0] + deltas[:, :1]  # [5, N]
    cols = state.positions[None, :, 1] + deltas[:, 1:]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    flat = jnp.clip(rows, 0, h - 1) * w + jnp.clip(cols, 0, w - 1)  # [5, N]
    # Few flat 1-D gathers (cheaper on CPU than multi-index ones): static and dynamic cell facts.
    static = jnp.where(params.obstacles, 2, (params.cell_goal >= 0).astype(jnp.int32)).reshape(-1)  # [H*W]
    cell_static = static[flat]
    goal_flat = params.goal_cells[jnp.maximum(state.goals, 0)]
    goal_flat = jnp.where(state.goals >= 0, goal_flat[:, 0] * w + goal_flat[:, 1], h * w)
    # 1 where an agent stands now, + 2 where some agent's current goal is.
    dynamic = (occupant != NIL).astype(jnp.int32) | jnp.zeros((h * w,), jnp.int32).at[goal_flat].set(2, mode="drop")
    cell_dynamic = dynamic[flat]

    actions = jnp.arange(NUM_ACTIONS, dtype=jnp.int32)[:, None]  # [5, 1]
    offset = (jnp.arange(n, dtype=jnp.int32) + state.time) % 4  # [N]
    rank = jnp.where(actions == NOOP, STAY_RANK, (actions - 1 - offset[None]) % 4)  # [5, N]

    dist = params.distances.reshape(-1)[jnp.maximum(state.goals, 0)[None] * (h * w) + flat]  # [5, N]
    # Materialise the gathers once: otherwise XLA fuses them into each consumer and repeats them.
    dist, cell_static, cell_dynamic = jax.lax.optimization_barrier((dist, cell_static, cell_dynamic))
    valid = inside & (cell_static < 2)  # staying is always valid
    task_cell = cell_static  # 1 on goal-set cells (pickups/drop-offs in mapd), where valid
    occupied, someones_goal = cell_dynamic & 1, cell_dynamic >> 1
    # dist - dist(here) is -1, 0 (staying) or +1: the distance order is this class order.
    goal_class = jnp.clip(dist - dist[:1] + 1, 0, 2)
    idle_class = jnp.where(actions == NOOP, 0, 1 + 4 * someones_goal + 2 * task_cell + occupied)
    has_goal = (state.goals >= 0)[None]
    key_class = jnp.where(has_goal, goal_class, idle_class)
    if tiebreak == GUIDED:
        keys = jnp.where(has_goal, _guided_keys(dist, valid, rank, actions), key_class * _CLASS_STRIDE + rank)
        return jnp.where(valid, keys, INVALID_KEY).astype(jnp.int32).T
    if tiebreak == "path":
        # The closer moves in action order, as env.paths.shortest_path_action breaks its ties
        # (staying is never in the closer class, so rank STAY_RANK keeps meaning "stay").
        rank = jnp.where(has_goal & (goal_class == 0), actions - 1, rank)
    keys = jnp.where(valid, key_class * _CLASS_STRIDE + rank, INVALID_KEY).astype(jnp.int32)
    return keys.T  # [N, 5]


_GUIDED_DIST_CAP = 2**26  # distances above it (unreachable) rank equal: 8 * cap fits an int32


def _guided_keys(dist: jax.Array, valid: jax.Array, rank: jax.Array, actions: jax.Array) -> jax.Array:
    """``[5, N]`` keys of agents with a goal under ``tiebreak="guided"``: the candidates ordered
    by the distance of the cell they lead to (any non-negative integer costs), ties broken as
    under ``"path"`` (closer moves by action index; staying before a move of equal or greater
    distance; the others by rotation rank). Key = position in that order * 5 + the action's
    code (``a - 1``, :data:`STAY_RANK` for staying), so :func:`_actions_of` reads the action
    without the rotation. On unit costs the order is ``"path"``'s exactly."""
    here = dist[:1]
    dist = jnp.minimum(dist, _GUIDED_DIST_CAP)
    stay = actions == NOOP
    sub = jnp.where(stay, 0, jnp.where(dist < jnp.minimum(here, _GUIDED_DIST_CAP), actions - 1, 1 + rank))
    order_key = jnp.where(valid, dist * 8 + sub, jnp.iinfo(jnp.int32).max)  # [5, N]
    position = jnp.sum(order_key[None, :, :] < order_key[:, None, :], axis=1)  # [5, N]: candidates before it
    code = jnp.where(stay, STAY_RANK, actions - 1)
    return position * _CLASS_STRIDE + code


def plan(params: EnvParams, state: EnvState, expert_state: PIBTState,
         tiebreak: str = "path") -> tuple[jax.Array, PIBTState]:
    """One PIBT step: a conflict-free joint action for one environment.

    Pure and jittable. ``jax.vmap(plan)`` over ``(params or None, state, expert_state)`` plans a
    batch of environments; the search loop then runs once for the whole batch (see
    :func:`_search_loop`), not as a generic batched ``while_loop``.

    Args:
      params: the env's :class:`EnvParams` (needs ``distances``).
      state: :class:`EnvState` of one environment (``positions [N, 2]``, ``goals [N]``, ...).
      expert_state: :class:`PIBTState` from :func:`init`.
      tiebreak: ``"path"`` (default) or ``"rotation"`` (static; see :func:`candidate_keys`).
    Returns:
      ``(actions [N] int32 in the env encoding, expert_state)``; the expert state is returned
      unchanged (the tie-break is fixed for the episode) so callers can thread it uniformly.
    """
    tiebreak = _check_tiebreak(tiebreak)
    inputs, w = _search_inputs(params, state, expert_state, tiebreak)
    last, _ = _search(*inputs, jnp.int32(w))
    return _actions_of(last[0], state, tiebreak), expert_state


def plan_with_order(params: EnvParams, state: EnvState, expert_state: PIBTState,
                    tiebreak: str = "path") -> tuple[jax.Array, jax.Array, PIBTState]:
    """:func:`plan` plus the order in which the agents' final assignments were committed.

    Same search and actions as :func:`plan`; the order comes from the write stamps the search
    keeps anyway (see :func:`_search_loop`), so it costs one ``[N]`` sort more than
    :func:`plan`. Vmappable (and nestable) like :func:`plan`.

    Args:
      params, state, expert_state, tiebreak: as :func:`plan`.
    Returns:
      ``(actions [N] int32, commit_order [N] int32, expert_state)``: ``commit_order[k]`` is the
      agent whose final assignment (its last write of its planned cell) was the k-th of the
      search, a permutation of ``0..N-1``. A pushed agent that fails and re-reserves its own
      cell, and the caller that then takes another candidate, count at that last write: a
      successful push puts the pusher before the pushed agent, a failed push puts the pushed
      agent before its caller.
    """
    tiebreak = _check_tiebreak(tiebreak)
    inputs, w = _search_inputs(params, state, expert_state, tiebreak)
    last, stamp = _search(*inputs, jnp.int32(w))
    return _actions_of(last[0], state, tiebreak), _order_of_stamps(stamp[0]), expert_state


def _order_of_stamps(stamp: jax.Array) -> jax.Array:
    """``[N]`` int32 agents by increasing ``stamp [N]`` (unique: one write per search step)."""
    n = stamp.shape[0]
    if n <= _ORDER_PACK_LIMIT:
        # Stamp then agent id in one int32, sorted as one array (cheaper than an argsort).
        # Fits: stamp <= 7N and N <= 2**14 give stamp << ceil(log2 N) <= 7 * 2**28 < 2**31.
        bits = tiebreak_bits(n)
        return jnp.sort((stamp << bits) | jnp.arange(n, dtype=jnp.int32)) & ((1 << bits) - 1)
    return jnp.argsort(stamp).astype(jnp.int32)


def _search_inputs(params: EnvParams, state: EnvState, expert_state: PIBTState, tiebreak: str):
    """``((keys [1, N, 5], here [1, N], occupant [1, H*W], order [1, N]), W)`` for the search."""
    w = params.obstacles.shape[1]
    here = (state.positions[:, 0] * w + state.positions[:, 1]).astype(jnp.int32)  # [N]
    occupant = _occupant(params, state)
    keys = _candidate_keys(params, state, occupant, tiebreak)
    order = priority_order(params, state, expert_state)
    # Materialised: XLA would otherwise fuse their producers into the loop body's gathers.
    keys, here, occupant, order = jax.lax.optimization_barrier((keys, here, occupant, order))
    return (keys[None], here[None], occupant[None], order[None]), w


def _actions_of(last: jax.Array, state: EnvState, tiebreak: str) -> jax.Array:
    """``[N]`` int32 actions named by the last taken keys ``last [N]`` (see :func:`candidate_keys`)."""
    # An agent's move is its last taken candidate, unless it ran out of candidates and stays;
    # the key's rank names the action: invert the rotation rank = (a - 1 - offset) mod 4, or,
    # in the closer class under "path", rank = a - 1.
    rank = last % _CLASS_STRIDE
    offset = (jnp.arange(last.shape[0], dtype=jnp.int32) + state.time) % 4
    moves = (rank + offset) % 4 + 1
    if tiebreak == "path":  # key < _CLASS_STRIDE: class 0, the closer class for an agent with a goal
        moves = jnp.where((last < _CLASS_STRIDE) & (state.goals >= 0), rank + 1, moves)
    if tiebreak == GUIDED:  # an agent with a goal: the key's code is the action (see _guided_keys)
        moves = jnp.where(state.goals >= 0, rank + 1, moves)
    actions = jnp.where(rank == STAY_RANK, NOOP, moves)
    return jnp.where(last == _FAILED, NOOP, actions).astype(jnp.int32)


# Per-agent word of the search: (last << _STAMP_BITS) | stamp, where ``last`` is the key of the
# candidate taken last (_NONE before the first, _FAILED once the agent ran out of candidates and
# stays; 6 bits) and ``stamp`` is 1 + the search step of the agent's latest write (a take or a
# failure), 0 while the agent is unplanned. The stamp is both the "planned" flag and the commit
# order (plan_with_order sorts it). A search takes at most 6N + ceil(N/4) <= 7N steps (see
# _search_loop) and N <= 2**22 (env.maps.MAX_CELLS cells), so the stamp fits 25 bits and the word
# stays <= 63 * 2**25 + 2**25 - 1 = 2**31 - 1.
_STAMP_BITS = 25
_STAMP_MASK = (1 << _STAMP_BITS) - 1
_NONE = 0
_FAILED = INVALID_KEY
_KEY_BIAS = 1  # ``last`` holds key + 1 so that _NONE = 0 sits below every key

_PACK_LIMIT = 2**15 - 1
"""Below this many agents the occupant and reservation of a cell share one int32."""

_ORDER_PACK_LIMIT = 2**14
"""Up to this many agents the commit order sorts one packed int32 per agent (stamp, agent)."""

_UNROLL = 1
"""Search steps per ``while_loop`` iteration (a step after the search ended is a no-op)."""

_ROOT_WINDOW = 4
"""Roots (next agents in priority order) inspected per step when no call is open. Many agents
are planned by being pushed before their own turn; looking a few roots ahead skips them without
spending a step on each."""


def _set(x: jax.Array, index: jax.Array, value: jax.Array) -> jax.Array:
    """``x.at[index].set(value)`` for indices that are unique (no two writes to one slot) and
    non-negative; out-of-range indices drop their write (how finished environments skip)."""
    return x.at[index].set(value, mode="drop", unique_indices=True, wrap_negative_indices=False)


def _get(x: jax.Array, index: jax.Array) -> jax.Array:
    """``x[index]`` for indices known to be in bounds and non-negative (skips the wrap-around
    and clamping work of general indexing, which in the search loop runs at every step)."""
    return x.at[index].get(mode="promise_in_bounds", wrap_negative_indices=False)


@jax.custom_batching.custom_vmap
def _search(keys: jax.Array, here: jax.Array, occupant: jax.Array, order: jax.Array, width: jax.Array):
    """The PIBT search for B environments: ``(last [B, N], stamp [B, N])`` (see :func:`_search_loop`)."""
    last, stamp, _ = _search_loop(keys, here, occupant, order, width)
    return last, stamp


@_search.def_vmap
def _search_vmap(axis_size, in_batched, keys, here, occupant, order, width):
    # Fold the new batch axis into the existing one ([V, B, ...] -> [V * B, ...]) and run one
    # search for all V * B environments; this nests, so vmap of vmap stays one loop. The map
    # width must be the same for the whole batch (vmapped params share a shape).
    args = [x if batched else jnp.broadcast_to(x, (axis_size, *x.shape))
            for x, batched in zip((keys, here, occupant, order), in_batched[:4])]
    if in_batched[4]:
        width = width[0]
    b = args[0].shape[1]
    last, stamp = _search(*(x.reshape(axis_size * b, *x.shape[2:]) for x in args), width)
    return (last.reshape(axis_size, b, -1), stamp.reshape(axis_size, b, -1)), (True, True)


def _search_loop(keys: jax.Array, here: jax.Array, occupant: jax.Array, order: jax.Array, width,
                unroll: int = _UNROLL, fixed: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The PIBT search (``funcPIBT`` with an explicit stack) for B environments at once.

    Args:
      keys: ``[B, N, 5]`` int32 candidate keys in action order (:func:`candidate_keys`).
      here: ``[B, N]`` int32 current flat cells ``r * W + c``.
      occupant: ``[B, H*W]`` int32 agent on each cell now, ``NIL`` if none.
      order: ``[B, N]`` int32 agents by decreasing priority.
      width: W, the map width (a scalar; static or traced).
      unroll: search steps per loop iteration (static; a tuning knob).
      fixed: optional ``[B, N]`` int32 flat cell per agent, ``NIL`` for a free agent: the
        constrained search of LaCAM's successor generator (:mod:`experts.lacam`). A fixed agent
        starts planned, its cell reserved (``last`` = the key of that cell, stamp 1), so it is
        never called nor pushed, and the free agents plan around it exactly as PIBT plans around
        an agent assigned earlier. A fixed cell must be one of the agent's valid candidates.
        An environment whose agents are all fixed does no step. ``None`` (the default): the
        unconstrained search.
    Returns:
      ``(last [B, N] int32 key of each agent's final candidate, or _FAILED if it stays after
      running out of candidates; stamp [B, N] int32 1 + the search step of each agent's final
      write, unique within an environment; steps [] int32 search steps taken)``.

    funcPIBT(i) as a state machine over an explicit stack. In each step, in every environment
    at once: when no call is open, a call is opened for the first unplanned agent among the next
    ``_ROOT_WINDOW`` in priority order (planned ones are passed over). Then the agent i on top
    of the stack resumes its candidate loop after its last taken key: a candidate v is
    *skipped* if it is invalid, reserved, or held by an agent j planned into i's cell (a swap);
    the not-skipped candidate of smallest key is *taken*: v is reserved for i, and if j exists,
    is not i and is unplanned, funcPIBT(j) is called (push). Otherwise the call succeeds, and so
    does every open call below it (pypibt returns True up the chain at once), so the stack
    empties. An agent with no candidate left stays (reserves its own cell) and its call fails
    (pop); its caller resumes its own loop in the next step. The reservation the caller made on
    the failed agent's cell has been overwritten by the failed agent, exactly as in pypibt.

    Skipping changes nothing, so all skips up to the next take happen in the same step (all 5
    candidates are checked at once): a step is one take or one failure, or (no call open and
    the next ``_ROOT_WINDOW`` roots all planned) only advances the root. Every agent is called
    at most once and takes at most 5 candidates, so the loop ends within 6N + ceil(N/4) steps.

    The swap test "j is planned into i's cell" reads the reservation of i's cell: a reservation
    is never left stale (an agent only moves on from a reserved cell after the occupant it
    pushed there failed, and that occupant then re-reserved its own cell), so ``reserved[here_i]
    == j`` exactly when j's next cell is i's cell.

    Every write of an agent's word stores the search step (its stamp, see ``_STAMP_BITS``); a
    step writes for one agent per environment, so sorting the stamps gives the commit order.
    The B environments share one loop over flat ``[B * X]`` arrays updated by scatters that
    drop the writes of finished environments (a ``jax.vmap`` of a ``while_loop`` would select
    between old and new values of every carried array, the whole ``[B, H*W]`` grid, each
    iteration).
    """
    b, n, _ = keys.shape
    hw = occupant.shape[1]
    env = jnp.arange(b, dtype=jnp.int32)
    agent_base, cell_base = env * n, env * hw
    # One gather reads an agent's row: its 5 candidate keys and its cell.
    rows = jnp.concatenate([keys, here[..., None]], axis=-1).reshape(-1)  # [B * N * 6]
    row_len = NUM_ACTIONS + 1
    order = order.reshape(-1)
    occupant = occupant.reshape(-1)
    # A cell's occupant now and its reservation share one int32 (16 bits each, +1 so that NIL is
    # 0) when N allows: one gather per candidate instead of two, and half the memory.
    packed = n < _PACK_LIMIT
    if packed:
        grid = occupant + 1  # reserved field (high half) NIL
    else:
        grid = jnp.full_like(occupant, NIL)  # reservations only; occupants stay in `occupant`
    # Materialise the read-only inputs: XLA would fuse their producers into the loop body's
    # gathers and recompute them at every step.
    rows, order, occupant = jax.lax.optimization_barrier((rows, order, occupant))
    # Out-of-range indices, distinct per environment (scatters promise unique indices): a write
    # there is dropped, which is how an environment with nothing to do this step skips it.
    drop_n, drop_hw = b * n + env, b * hw + env
    row_slots = jnp.arange(row_len, dtype=jnp.int32)
    window = jnp.arange(_ROOT_WINDOW, dtype=jnp.int32)
    deltas = jnp.asarray(ACTION_DELTAS)
    flat_delta = (deltas[:, 0] * width + deltas[:, 1]).astype(jnp.int32)  # [5]

    def read_cells(grid, index):
        """``(occupant, reserved)`` of the cells at flat ``index`` (NIL where none)."""
        if packed:
            x = _get(grid, index)
            return (x & 0xFFFF) - 1, (x >> 16) - 1
        return _get(occupant, index), _get(grid, index)

    def cond(c):
        return jnp.any((c["root"] < n) | (c["depth"] > 0))

    def body(c):
        for u in range(unroll):
            c = one_step(c, c["steps"] + u)
        return dict(c, steps=c["steps"] + unroll)

    def one_step(c, step):
        word, grid, stack, bottom, depth, root = (c[k] for k in ("word", "grid", "stack", "bottom", "depth", "root"))
        # Open a call for the first unplanned agent among the next roots, if no call is open.
        no_call = depth == 0
        ahead = root[:, None] + window[None]  # [B, R]
        a = _get(order, agent_base[:, None] + jnp.minimum(ahead, n - 1))  # [B, R]
        unplanned = (ahead < n) & ((_get(word, agent_base[:, None] + a) & _STAMP_MASK) == 0)
        # Masked reductions, not argmax + take_along_axis: XLA fuses them into the loop's
        # fusions instead of emitting gathers (each extra loop-body op costs on CPU).
        first = jnp.min(jnp.where(unplanned, window[None], _ROOT_WINDOW), axis=1)
        found = first < _ROOT_WINDOW
        a = jnp.sum(jnp.where(window[None] == first[:, None], a, 0), axis=1)
        start = no_call & found
        root = jnp.minimum(jnp.where(no_call, jnp.where(found, root + first + 1, root + _ROOT_WINDOW), root), n)
        depth = jnp.where(start, 1, depth)
        bottom = jnp.where(start, a, bottom)  # the first call lives outside the stack array
        i = jnp.where(depth <= 1, bottom, _get(stack, agent_base + jnp.maximum(depth - 1, 0)))
        active = depth > 0

        # The top agent's not-skipped candidate of smallest key above its last taken one.
        gi = agent_base + i
        last = _get(word, gi) >> _STAMP_BITS
        row = _get(rows, gi[:, None] * row_len + row_slots[None])  # [B, 6]
        key, hi = row[:, :NUM_ACTIONS], row[:, NUM_ACTIONS]
        v = jnp.clip(hi[:, None] + flat_delta[None], 0, hw - 1)  # [B, 5]; invalid ones unused
        # Candidate 0 is staying (NOOP), so its cell is i's own: the agent planned into i's cell,
        # if any, is its reservation.
        j, held = read_cells(grid, cell_base[:, None] + v)  # [B, 5]
        mine = held[:, 0]
        ok = (key != INVALID_KEY) & (key + _KEY_BIAS > last[:, None]) & (held == NIL)
        ok = ok & ~((j != NIL) & (j == mine[:, None]))
        masked = jnp.where(ok, key, INVALID_KEY)
        k = jnp.min(masked, axis=1)  # keys are unique per agent: k names the candidate
        takes = active & (k < INVALID_KEY)
        fails = active & (k == INVALID_KEY)
        chosen = masked == k[:, None]
        v = jnp.sum(jnp.where(chosen, v, 0), axis=1)
        j = jnp.where(takes, jnp.sum(jnp.where(chosen, j, 0), axis=1), NIL)

        cell = jnp.where(fails, hi, v)
        target = jnp.where(active, cell_base + cell, drop_hw)
        if packed:  # the cell's occupant is j for a take and i itself for a failure (it stays)
            grid = _set(grid, target, ((i + 1) << 16) | (jnp.where(fails, i, j) + 1))
        else:
            grid = _set(grid, target, i)
        new_last = jnp.where(fails, _FAILED, k + _KEY_BIAS)
        word = _set(word, jnp.where(active, gi, drop_n), (new_last << _STAMP_BITS) | (step + 1))

        j_unplanned = (_get(word, agent_base + jnp.maximum(j, 0)) & _STAMP_MASK) == 0
        push = takes & (j != NIL) & (j != i) & j_unplanned
        succeeds = takes & ~push
        slot = agent_base + jnp.minimum(depth, n - 1)  # depth < n whenever push holds
        stack = _set(stack, jnp.where(push, slot, drop_n), j)
        depth = jnp.where(push, depth + 1, jnp.where(succeeds, 0, jnp.where(fails, depth - 1, depth)))
        return dict(word=word, grid=grid, stack=stack, bottom=bottom, depth=depth, root=root, steps=c["steps"])

    word, root = jnp.zeros((b * n,), jnp.int32), jnp.zeros((b,), jnp.int32)
    if fixed is not None:
        word, grid, root = _fix_agents(fixed, keys, here, grid, flat_delta, packed)
    carry = dict(
        word=word,
        grid=grid,
        stack=jnp.zeros((b * n,), jnp.int32),
        bottom=jnp.zeros((b,), jnp.int32),
        depth=jnp.zeros((b,), jnp.int32),
        root=root,
        steps=jnp.int32(0),
    )
    carry = jax.lax.while_loop(cond, body, carry)
    word = carry["word"].reshape(b, n)
    last = word >> _STAMP_BITS
    last = jnp.where(last == _FAILED, _FAILED, last - _KEY_BIAS)
    return last, word & _STAMP_MASK, carry["steps"]




def _fix_agents(fixed: jax.Array, keys: jax.Array, here: jax.Array, grid: jax.Array, flat_delta: jax.Array,
                packed: bool) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Initial ``(word [B*N], grid [B*H*W], root [B])`` of a search with fixed agents (see
    :func:`_search_loop`'s ``fixed``)."""
    b, n = fixed.shape
    hw = grid.shape[0] // b
    is_fixed = fixed != NIL
    # The key of the fixed cell among the agent's candidates (keys are unique per agent).
    cand = here[..., None] + flat_delta  # [B, N, 5]
    match = (cand == fixed[..., None]) & (keys != INVALID_KEY)
    fixed_key = jnp.min(jnp.where(match, keys, INVALID_KEY - 1), axis=-1)
    word = jnp.where(is_fixed, ((fixed_key + _KEY_BIAS) << _STAMP_BITS) | 1, 0).reshape(-1)
    # Reserve the fixed cells. Two fixed agents on one cell (inconsistent constraints) leave one
    # reservation; the caller detects the conflict in the result (both agents keep that cell).
    cells = jnp.where(is_fixed, jnp.arange(b, dtype=jnp.int32)[:, None] * hw + fixed, b * hw).reshape(-1)
    agent = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n)).reshape(-1)
    if packed:
        now = grid.at[cells].get(mode="fill", fill_value=0) & 0xFFFF
        grid = grid.at[cells].set(((agent + 1) << 16) | now, mode="drop")
    else:
        grid = grid.at[cells].set(agent, mode="drop")
    root = jnp.where(jnp.all(is_fixed, axis=1), n, 0).astype(jnp.int32)
    return word, grid, root
