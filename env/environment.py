"""The environment: pure ``reset`` / ``step`` over :class:`env.types.EnvState` (SPEC §3.3–3.7).

::

    from env.map_specs import load_map
    env = Environment(load_map("warehouse_small"), EnvConfig(num_agents=64, task="mapd"))
    state = env.reset(jax.random.key(0))
    state, reward, done, info = env.step(jax.random.key(1), state, actions)   # actions [N]

N is ``config.num_agents``. ``reset`` and ``step`` are pure and jittable; ``jax.vmap`` over
keys/states batches them. ``params`` defaults to the environment's own map constants; passing
it explicitly (a pytree) keeps it out of a jitted program's constants and lets same-shaped maps
be vmapped. ``step`` never auto-resets (see :class:`env.wrappers.ObservationWrapper`).

One step, in order: the move (:func:`env.dynamics.resolve_moves`; a refused move is
``blocked`` and counted in ``state.collisions``), goals reached (an agent standing on its goal
after the move), the task's goal bookkeeping (:func:`env.tasks.advance`), rewards
(:func:`env.rewards.step_rewards`), done (:func:`env.tasks.termination`: the time limit, or in
``mapf`` every agent on its goal).

The ``[G, H, W]`` int32 distance table can outgrow a machine; the constructor checks it against
a memory budget before allocating anything (:func:`table_bytes`, ``memory_budget``).
"""

from __future__ import annotations

import dataclasses
import os
import re
from typing import Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from env import analysis, dynamics, rewards, tasks
from env.errors import InputError
from env.maps import GridMap, check_free_cells
from env.types import DROPPING, IDLE, EnvConfig, EnvParams, EnvState, StepInfo

MEMORY_BUDGET_VAR = "SEPAR_MEMORY_BUDGET"
"""Environment variable holding the default memory budget of :class:`Environment` (bytes)."""

DEFAULT_MEMORY_BUDGET = 4 << 30
"""Memory budget (bytes) of the per-map tables when neither the argument nor the variable is set."""

# Per-cell allowance for the smaller per-map tables (cell_goal, obstacle copies, the observer's
# [H, W] + [H, W, 5] int32 corridor tables): keeps the estimate an upper bound.
_PER_CELL_BYTES = 64

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


@dataclasses.dataclass(frozen=True, eq=False)
class Instance:
    """Fixed starts and goal sequences (a scenario), host-side numpy, ``(row, col)``.

    Attributes:
      starts: ``[N, 2]`` int start cells.
      goals: list of N goal sequences, each ``[L_i, 2]`` (``mapf`` uses the first entry).
      name: label for messages.
    """

    starts: np.ndarray
    goals: list
    name: str = "instance"


@dataclasses.dataclass(frozen=True, eq=False)
class OrderTable:
    """MAPD orders from a file: ``pickups [K, 2]``, ``dropoffs [K, 2]``, ``release [K]`` steps."""

    pickups: np.ndarray
    dropoffs: np.ndarray
    release: np.ndarray
    name: str = "orders"


class Environment:
    """A jittable multi-agent grid environment for ``mapf``, ``lmapf`` and ``mapd``.

    Args:
      grid_map: the map (see :mod:`env.maps`, :mod:`env.warehouse`).
      config: static :class:`EnvConfig`; ``num_agents`` must match an instance's agent count.
      instance: optional fixed starts and goal sequences (e.g. a POGEMA scenario).
      orders: optional MAPD order table (e.g. from :func:`env.orders.load_orders_csv`).
      distances: build the ``[G, H, W]`` BFS distance tables (the expert and the observation
        need them; a dynamics-only benchmark can skip them).
      memory_budget: bytes the per-map tables may take while they are built (an int, or a
        string such as ``"8G"``, :func:`parse_bytes`); default: ``$SEPAR_MEMORY_BUDGET``, else
        :data:`DEFAULT_MEMORY_BUDGET` (4 GiB). A map whose tables would need more
        (:func:`table_bytes`) is refused before anything is allocated, with an
        :class:`InputError` naming the bytes and the ways out (``EnvConfig.max_goal_cells``, a
        larger budget, a smaller map).

    Goal set: MAPD uses pickups ∪ drop-offs (∪ the order file's cells); an instance its own
    goals; otherwise every goal-eligible free cell of the largest connected component (at most
    ``config.max_goal_cells`` of them, spread evenly). Random starts come from the
    start-eligible cells of that component, so every sampled goal is reachable; an instance's
    goal unreachable from its agent's start is an :class:`InputError` at build time.

    Raises:
      InputError: a bad instance, order table or budget, a map that cannot host the task, or
        tables over the memory budget.
    """

    def __init__(
        self,
        grid_map: GridMap,
        config: EnvConfig = EnvConfig(),
        instance: Optional[Instance] = None,
        orders: Optional[OrderTable] = None,
        distances: bool = True,
        memory_budget: Union[int, str, None] = None,
    ):
        self.grid_map = grid_map
        self.config = config
        self.memory_budget = resolve_memory_budget(memory_budget)
        self.params = _build_params(grid_map, config, instance, orders, distances, self.memory_budget)

    @property
    def num_agents(self) -> int:
        return self.config.num_agents

    # ------------------------------------------------------------------ pure API
    def reset(self, key: jax.Array, params: Optional[EnvParams] = None) -> EnvState:
        """A fresh episode. ``key``: PRNG key. Returns the initial :class:`EnvState`."""
        params = self.params if params is None else params
        cfg = self.config
        n = cfg.num_agents
        k_start, k_goal, k_order = jax.random.split(key, 3)
        if params.fixed_starts is not None:
            positions = params.fixed_starts
        else:
            s = params.start_cells.shape[0]
            positions = params.start_cells[jax.random.permutation(k_start, s)[:n]]
        zeros = jnp.zeros((n,), jnp.int32)
        if cfg.task == "mapd":
            goals, phases = jnp.full((n,), -1, jnp.int32), jnp.full((n,), IDLE, jnp.int32)
        elif params.goal_sequences is not None:
            goals, phases = params.goal_sequences[:, 0], jnp.full((n,), DROPPING, jnp.int32)
        else:
            g = params.goal_cells.shape[0]
            if cfg.task == "mapf" and g >= n:
                goals = jax.random.permutation(k_goal, g)[:n].astype(jnp.int32)
            else:
                goals = jax.random.randint(k_goal, (n,), 0, g, dtype=jnp.int32)
            phases = jnp.full((n,), DROPPING, jnp.int32)
        state = EnvState(
            positions=positions.astype(jnp.int32),
            goals=goals,
            phases=phases,
            orders=jnp.full((n,), -1, jnp.int32),
            sequence_index=zeros,
            orders_assigned=jnp.int32(0),
            order_key=k_order,
            time=jnp.int32(0),
            steps_since_goal=zeros,
            arrival_step=zeros,
            goals_reached=zeros,
            deliveries=zeros,
            collisions=zeros,
        )
        if cfg.task == "mapd":
            state = tasks.assign_orders(cfg, params, state)
        return state

    def step(
        self, key: jax.Array, state: EnvState, actions: jax.Array, params: Optional[EnvParams] = None
    ) -> tuple[EnvState, jax.Array, jax.Array, StepInfo]:
        """One joint step.

        Args:
          key: PRNG key (used for sampled ``lmapf`` goals).
          state: the current state.
          actions: ``[N]`` int in the env encoding.
          params: map constants (default: this environment's).
        Returns:
          ``(state, reward [N] float32, done [] bool, info StepInfo)``.
        """
        params = self.params if params is None else params
        cfg = self.config
        # move
        positions, blocked = dynamics.resolve_moves(state.positions, actions, params.obstacles, cfg.collision)
        state = state.replace(positions=positions, time=state.time + 1, collisions=state.collisions + blocked)
        # goals reached: judged against the goals held before the step
        reached = tasks.reached_goals(params, state.goals, positions)
        # tasks advance
        state, events = tasks.advance(cfg, key, params, state, reached)
        # rewards
        reward = rewards.step_rewards(cfg, blocked, events.final, events.picked)
        # done
        terminated, truncated = tasks.termination(cfg, state, reached)
        info = StepInfo(
            blocked=blocked,
            reached_goal=reached,
            delivered=events.delivered,
            terminated=terminated,
            truncated=truncated,
        )
        return state, reward, terminated | truncated, info

    # ------------------------------------------------------------------ helpers
    def goal_positions(self, state: EnvState, params: Optional[EnvParams] = None) -> jax.Array:
        """``[N, 2]`` int32 current goal cells; an IDLE agent's own position stands in."""
        params = self.params if params is None else params
        cells = params.goal_cells[jnp.maximum(state.goals, 0)]
        return jnp.where((state.goals >= 0)[:, None], cells, state.positions)

    def metrics(self, state: EnvState, params: Optional[EnvParams] = None) -> dict:
        """Episode metrics of a state (jittable; scalars).

        ``throughput`` = goals reached per step (MAPD counts pickups and drop-offs, as the
        paper), ``deliveries_per_step``, ``collisions`` (blocked moves),
        ``blocked_per_agent_step``; for ``mapf`` also ``on_goal``, ``success`` (all on goal),
        ``soc`` (sum over agents of the arrival step, or the steps taken if off its goal) and
        ``makespan``.
        """
        params = self.params if params is None else params
        steps = jnp.maximum(state.time, 1).astype(jnp.float32)
        out = {
            "steps": state.time,
            "goals_reached": jnp.sum(state.goals_reached),
            "deliveries": jnp.sum(state.deliveries),
            "throughput": jnp.sum(state.goals_reached) / steps,
            "deliveries_per_step": jnp.sum(state.deliveries) / steps,
            "collisions": jnp.sum(state.collisions),
            "blocked_per_agent_step": jnp.sum(state.collisions) / (steps * state.positions.shape[0]),
        }
        if self.config.task == "mapf":
            cost = jnp.where(state.arrival_step > 0, state.arrival_step, state.time)
            on_goal = state.arrival_step > 0
            out.update(
                on_goal=jnp.sum(on_goal),
                success=jnp.all(on_goal),
                soc=jnp.sum(cost),
                makespan=jnp.max(cost),
            )
        return out


# ---------------------------------------------------------------------- memory budget
def parse_bytes(text: Union[int, str], what: str = "memory budget") -> int:
    """A byte count from ``4294967296``, ``"512M"``, ``"8G"``, ``"8GiB"``, ``"1.5g"`` (binary units).

    Args:
      text: an int, or a number with an optional suffix K, M, G or T (powers of 1024), which
        may be followed by ``B`` or ``iB``; case and spaces do not matter.
      what: the input's name for the error message.
    Returns:
      bytes, a positive int.
    Raises:
      InputError: not a positive byte count.
    """
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        value = int(text)
    else:
        m = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*([kmgt]?)(?:i?b)?\s*", str(text), flags=re.IGNORECASE)
        if not m:
            raise InputError(f"{what}: {text!r} is not a byte count (e.g. 4294967296, 512M, 8G)")
        value = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if value < 1:
        raise InputError(f"{what}: must be a positive number of bytes, got {text!r}")
    return value


def resolve_memory_budget(memory_budget: Union[int, str, None] = None) -> int:
    """The budget in bytes: the argument, else ``$SEPAR_MEMORY_BUDGET``, else 4 GiB.

    Raises:
      InputError: a value that is not a positive byte count (naming where it came from).
    """
    if memory_budget is not None:
        return parse_bytes(memory_budget, "memory_budget")
    env_value = os.environ.get(MEMORY_BUDGET_VAR, "").strip()
    if env_value:
        return parse_bytes(env_value, MEMORY_BUDGET_VAR)
    return DEFAULT_MEMORY_BUDGET


def format_bytes(n: int) -> str:
    """``n`` bytes in binary units with one decimal: ``"30.2 GiB"``, ``"512.0 MiB"``, ``"12 B"``."""
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def table_bytes(shape: tuple[int, int], num_goals: int, with_distances: bool = True) -> int:
    """Peak bytes of building the per-map tables of an ``H x W`` map with G goal cells.

    The ``[G, H, W]`` int32 distance table counts twice (built in numpy, then copied to the
    device; on CPU both copies share the host's memory until the first is freed), plus the
    BFS working memory (:func:`env.analysis.bfs_working_bytes`) and an allowance of
    ``64 B`` per cell for the smaller ``[H, W]``-sized tables (``cell_goal``, the observer's
    corridor tables).

    Args:
      shape: ``(H, W)``.
      num_goals: G.
      with_distances: False when the distance table is not built.
    Returns:
      bytes (int).
    """
    h, w = (int(x) for x in shape)
    total = _PER_CELL_BYTES * h * w
    if with_distances:
        total += 2 * num_goals * h * w * 4 + analysis.bfs_working_bytes((h, w), num_goals)
    return total


def _check_memory(name: str, shape: tuple[int, int], num_goals: int, budget: int, sampled_goals: bool) -> None:
    """Raises InputError (one line: bytes, budget, ways out) when the tables exceed ``budget``."""
    need = table_bytes(shape, num_goals)
    if need <= budget:
        return
    h, w = shape
    table = num_goals * h * w * 4
    per_goal = 2 * h * w * 4
    need_g = -(-need // (1 << 30))  # a budget that would do, rounded up to whole GiB
    # The largest goal set that fits (the working memory of a full chunk, so it is not an overestimate).
    fits = (budget - table_bytes(shape, 0, with_distances=False) - analysis.bfs_working_bytes(shape, num_goals)) // per_goal
    if sampled_goals and fits >= 1:
        bound = f"bound the goal set with max_goal_cells (<= {fits:,} fits; CLI --max-goal-cells N, training --set env.max_goal_cells=N), "
    elif sampled_goals:
        bound = "bound the goal set with max_goal_cells (CLI --max-goal-cells N, training --set env.max_goal_cells=N), "
    else:
        bound = "use fewer goal cells (instance goals, pickups and drop-offs), "
    raise InputError(
        f"{name}: the distance tables would need {format_bytes(need)} ({need:,} B) to build, over the memory budget of "
        f"{format_bytes(budget)}: distance table {format_bytes(table)} = {num_goals:,} goal cells x {h} x {w} x 4 B, "
        f"held twice while copied to the device, plus working memory; "
        f"{bound}raise the budget ({MEMORY_BUDGET_VAR}={need_g}G or Environment(memory_budget=...)), or use a smaller map"
    )


# ---------------------------------------------------------------------- building the constants
def _cells_of(mask: np.ndarray) -> np.ndarray:
    return np.argwhere(mask).astype(np.int32).reshape(-1, 2)


def _build_params(
    grid_map: GridMap,
    cfg: EnvConfig,
    instance: Optional[Instance],
    orders: Optional[OrderTable],
    with_distances: bool,
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
) -> EnvParams:
    free = grid_map.free
    labels = analysis.connected_components(free)
    main = analysis.largest_component_mask(free)
    n = cfg.num_agents
    name = grid_map.name
    h, w = free.shape

    fixed_starts = goal_sequences = lengths = None
    order_pickups = order_dropoffs = order_release = None
    pickups = grid_map.pickups.reshape(-1, 2)
    dropoffs = grid_map.dropoffs.reshape(-1, 2)

    if instance is not None:
        starts = np.asarray(instance.starts, dtype=np.int64).reshape(-1, 2)
        if starts.shape[0] != n:
            raise InputError(f"{instance.name}: has {starts.shape[0]} agents, the config asks for {n}")
        check_free_cells(starts, grid_map.obstacles, f"{instance.name}: start")
        if len({(int(r), int(c)) for r, c in starts}) != n:
            raise InputError(f"{instance.name}: two agents share a start cell")
        fixed_starts = starts.astype(np.int32)

    if cfg.task == "mapd":
        if orders is not None:
            check_free_cells(orders.pickups, grid_map.obstacles, f"{orders.name}: pickup")
            check_free_cells(orders.dropoffs, grid_map.obstacles, f"{orders.name}: drop-off")
            pickups = np.concatenate([pickups, orders.pickups.reshape(-1, 2)])
            dropoffs = np.concatenate([dropoffs, orders.dropoffs.reshape(-1, 2)])
        if len(pickups) == 0 or len(dropoffs) == 0:
            raise InputError(f"{name}: task mapd needs pickup and drop-off cells; this map has {len(pickups)} pickups and {len(dropoffs)} drop-offs")
        goal_cells = np.unique(np.concatenate([pickups, dropoffs]), axis=0).astype(np.int32)
        goal_labels = labels[goal_cells[:, 0], goal_cells[:, 1]]
        if len(np.unique(goal_labels)) > 1:
            raise InputError(f"{name}: pickup and drop-off cells are not all connected to each other")
        main = labels == goal_labels[0]
    elif instance is not None:
        seqs = []
        for i, seq in enumerate(instance.goals):
            seq = np.asarray(seq, dtype=np.int64).reshape(-1, 2)
            if len(seq) == 0:
                raise InputError(f"{instance.name}: agent {i} has no goal")
            if cfg.task == "mapf":
                seq = seq[:1]
            check_free_cells(seq, grid_map.obstacles, f"{instance.name}: agent {i} goal")
            r0, c0 = fixed_starts[i]
            unreachable = labels[seq[:, 0], seq[:, 1]] != labels[r0, c0]
            if unreachable.any():
                r, c = seq[int(np.argmax(unreachable))]
                raise InputError(f"{instance.name}: agent {i}'s goal ({r}, {c}) is unreachable from its start ({r0}, {c0})")
            seqs.append(seq)
        goal_cells = np.unique(np.concatenate(seqs), axis=0).astype(np.int32)
    else:
        k = cfg.max_goal_cells
        if cfg.task == "mapf" and 0 < k < n:
            raise InputError(f"max_goal_cells: {k} is fewer than the {n} agents; mapf needs a distinct goal per agent (use 0 or >= {n})")
        goal_cells = _cells_of(main & grid_map.goal_mask)
        if len(goal_cells) == 0:
            raise InputError(f"{name}: no goal-eligible free cell in the largest connected component")
        if k > 0:
            goal_cells = analysis.spread_cells(goal_cells, k)  # unchanged when k >= G
    if with_distances:
        # Before anything of size G x H x W exists: a refused map costs milliseconds.
        _check_memory(name, (h, w), len(goal_cells), memory_budget, sampled_goals=instance is None and cfg.task != "mapd")

    start_cells = _cells_of(main & grid_map.start_mask)
    if fixed_starts is None and len(start_cells) < n:
        raise InputError(f"{name}: {n} agents but only {len(start_cells)} free start cells (in the largest connected region)")
    if fixed_starts is not None and cfg.task == "mapd":
        off = ~main[fixed_starts[:, 0], fixed_starts[:, 1]]
        if off.any():
            r, c = fixed_starts[int(np.argmax(off))]
            raise InputError(f"{instance.name}: start ({r}, {c}) cannot reach the pickup and drop-off cells")

    cell_goal = np.full((h, w), -1, np.int32)
    cell_goal[goal_cells[:, 0], goal_cells[:, 1]] = np.arange(len(goal_cells), dtype=np.int32)

    if instance is not None and cfg.task != "mapd":
        longest = max(len(s) for s in seqs)
        goal_sequences = np.zeros((n, longest), np.int32)
        lengths = np.zeros((n,), np.int32)
        for i, seq in enumerate(seqs):
            ids = cell_goal[seq[:, 0], seq[:, 1]]
            goal_sequences[i, : len(ids)] = ids
            goal_sequences[i, len(ids) :] = ids[-1]
            lengths[i] = len(ids)
    if orders is not None and cfg.task == "mapd":
        order_pickups = cell_goal[orders.pickups[:, 0], orders.pickups[:, 1]]
        order_dropoffs = cell_goal[orders.dropoffs[:, 0], orders.dropoffs[:, 1]]
        order_release = np.asarray(orders.release, np.int32)

    distances = None
    if with_distances:
        distances = analysis.bfs_distances(free, goal_cells)

    def dev(x):
        return None if x is None else jnp.asarray(x)

    return EnvParams(
        obstacles=jnp.asarray(grid_map.obstacles),
        goal_cells=jnp.asarray(goal_cells),
        cell_goal=jnp.asarray(cell_goal),
        start_cells=jnp.asarray(start_cells),
        pickup_ids=jnp.asarray(cell_goal[pickups[:, 0], pickups[:, 1]] if cfg.task == "mapd" else np.zeros((0,), np.int32)),
        dropoff_ids=jnp.asarray(cell_goal[dropoffs[:, 0], dropoffs[:, 1]] if cfg.task == "mapd" else np.zeros((0,), np.int32)),
        distances=dev(distances),
        fixed_starts=dev(fixed_starts),
        goal_sequences=dev(goal_sequences),
        goal_sequence_lengths=dev(lengths),
        order_pickups=dev(order_pickups),
        order_dropoffs=dev(order_dropoffs),
        order_release=dev(order_release),
    )
