"""Goal bookkeeping of the three task modes (SPEC §3.3), as pure functions of the state.

* ``mapf``: the goal never changes (like POGEMA's ``on_target: nothing``).
* ``lmapf``: on arrival the next goal at once (``on_target: restart``): drawn uniformly from
  the goal set except the current cell, or the next entry of the instance's goal sequence
  (cyclically, as POGEMA).
* ``mapd``: orders ``(pickup, drop-off)`` from a seeded stream (order ``k`` a pure function of
  the episode's order key and ``k``) or an order file; free agents, by index, take consecutive
  released orders; without one an agent stays IDLE.

After the move: :func:`reached_goals`, then :func:`advance` (returning the step's
:class:`GoalEvents`, which rewards and info come from), then :func:`termination`.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from env.types import DROPPING, IDLE, PICKING, EnvConfig, EnvParams, EnvState


def _mix32(x: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser: a bijective avalanche mix of ``uint32``."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def sample_new_goals(key: jax.Array, params: EnvParams, current: jax.Array) -> jax.Array:
    """``[N]`` goal ids drawn uniformly from the goal set, never the current goal ``[N]``.

    One 32-bit word is drawn from ``key`` and mixed with each agent's index by a counter-based
    hash (N PRNG draws per step would dominate its cost); the modulo bias is below G / 2^32.
    """
    g = params.goal_cells.shape[0]
    if g == 1:
        return jnp.zeros_like(current)
    word = jax.random.bits(key, (), jnp.uint32)
    agent = jnp.arange(current.shape[0], dtype=jnp.uint32)
    draw = (_mix32(word ^ _mix32(agent + jnp.uint32(0x9E3779B9))) % jnp.uint32(g - 1)).astype(jnp.int32)
    return jnp.where(draw >= current, draw + 1, draw)


def next_in_sequence(params: EnvParams, sequence_index: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Advances every agent's goal sequence by one (cyclic). Returns ``(goals [N], index [N])``."""
    index = (sequence_index + 1) % params.goal_sequence_lengths
    goals = jnp.take_along_axis(params.goal_sequences, index[:, None], axis=1)[:, 0]
    return goals, index


def orders_released(config: EnvConfig, params: EnvParams, time: jax.Array) -> jax.Array:
    """``[]`` int32 number of orders released by step ``time`` (a huge number = unlimited)."""
    if params.order_release is not None:
        return jnp.sum(params.order_release <= time).astype(jnp.int32)
    if config.order_rate <= 0.0:
        return jnp.int32(2**30)
    return (config.initial_orders + jnp.floor(config.order_rate * time)).astype(jnp.int32)


def order_cells(params: EnvParams, order_key: jax.Array, order_ids: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Pickup and drop-off goal ids ``([N], [N])`` of the orders ``order_ids [N]``."""
    if params.order_pickups is not None:
        k = params.order_pickups.shape[0]
        safe = jnp.clip(order_ids, 0, k - 1)
        return params.order_pickups[safe], params.order_dropoffs[safe]

    def one(order_id):
        kp, kd = jax.random.split(jax.random.fold_in(order_key, order_id))
        p = jax.random.randint(kp, (), 0, params.pickup_ids.shape[0])
        d = jax.random.randint(kd, (), 0, params.dropoff_ids.shape[0])
        return params.pickup_ids[p], params.dropoff_ids[d]

    return jax.vmap(one)(order_ids)


def orders_issued(config: EnvConfig, params: EnvParams, time: jax.Array) -> jax.Array:
    """``[]`` int32 orders issued so far (released, capped by the file's length)."""
    released = orders_released(config, params, time)
    if params.order_pickups is not None:
        released = jnp.minimum(released, params.order_pickups.shape[0])
    return released


def assign_orders(config: EnvConfig, params: EnvParams, state: EnvState) -> EnvState:
    """IDLE agents, ranked by index, take the next released orders (SPEC §3.3).

    Agents left without an order stay IDLE with goal -1.
    """
    idle = state.phases == IDLE
    available = orders_issued(config, params, state.time) - state.orders_assigned
    rank = jnp.cumsum(idle.astype(jnp.int32)) - 1
    takes = idle & (rank < available)
    order_ids = state.orders_assigned + rank
    pickup, _ = order_cells(params, state.order_key, order_ids)
    return state.replace(
        phases=jnp.where(takes, PICKING, state.phases),
        orders=jnp.where(takes, order_ids, state.orders),
        goals=jnp.where(takes, pickup, state.goals),
        orders_assigned=state.orders_assigned + jnp.sum(takes).astype(jnp.int32),
    )


def advance_mapd(
    config: EnvConfig, params: EnvParams, state: EnvState, reached: jax.Array
) -> tuple[EnvState, jax.Array, jax.Array]:
    """Phase transitions after a move. ``reached [N]`` bool: on the current goal.

    Returns ``(state, picked [N] bool, delivered [N] bool)``. A picker on its pickup switches
    to DROPPING toward the order's drop-off; a dropper on its drop-off completes the order and
    becomes IDLE, then takes a new order in the same step when one is released.
    """
    picked = reached & (state.phases == PICKING)
    delivered = reached & (state.phases == DROPPING)
    _, dropoff = order_cells(params, state.order_key, state.orders)
    state = state.replace(
        phases=jnp.where(picked, DROPPING, jnp.where(delivered, IDLE, state.phases)),
        goals=jnp.where(picked, dropoff, jnp.where(delivered, -1, state.goals)),
        orders=jnp.where(delivered, -1, state.orders),
        deliveries=state.deliveries + delivered.astype(jnp.int32),
    )
    return assign_orders(config, params, state), picked, delivered


class GoalEvents(NamedTuple):
    """What the agents achieved in one step, each ``[N]`` bool (``picked`` may be ``None``).

    Attributes:
      picked: reached its pickup (``mapd``); ``None`` in ``mapf``/``lmapf``, which have none.
      final: reached a final goal, paid the drop-off reward: a drop-off (``mapd``), a goal
        (``lmapf``), the first step of an arrival that then stays (``mapf``).
      delivered: completed an order (``mapd``); all False otherwise.
      counted: counted in ``EnvState.goals_reached`` and resets ``steps_since_goal``
        (``mapd``: pickups and drop-offs; ``lmapf``: goals; ``mapf``: arrivals).
    """

    picked: Optional[jax.Array]
    final: jax.Array
    delivered: jax.Array
    counted: jax.Array


def reached_goals(params: EnvParams, goals: jax.Array, positions: jax.Array) -> jax.Array:
    """``[N]`` bool: standing on the current goal. ``goals [N]`` goal-set ids (-1 = none, never
    reached), ``positions [N, 2]`` int32 cells after the move."""
    cell_of_goal = params.goal_cells[jnp.maximum(goals, 0)]
    return (goals >= 0) & jnp.all(positions == cell_of_goal, axis=-1)


def advance_lmapf(key: jax.Array, params: EnvParams, state: EnvState, reached: jax.Array) -> EnvState:
    """Agents on their goal (``reached [N]`` bool) get the next one at once: the next entry of
    their goal sequence when the instance has them, else a goal sampled with ``key``."""
    if params.goal_sequences is not None:
        new_goals, new_index = next_in_sequence(params, state.sequence_index)
        state = state.replace(sequence_index=jnp.where(reached, new_index, state.sequence_index))
    else:
        new_goals = sample_new_goals(key, params, state.goals)
    return state.replace(goals=jnp.where(reached, new_goals, state.goals))


def advance_mapf(state: EnvState, reached: jax.Array) -> tuple[EnvState, jax.Array]:
    """The goal stays; ``arrival_step`` keeps the step an agent arrived while it stays on it.

    ``state.time`` must already count this step. Returns ``(state, arrived [N] bool)``: on the
    goal this step and not the step before.
    """
    arrived = reached & (state.arrival_step == 0)
    arrival_step = jnp.where(reached, jnp.where(arrived, state.time, state.arrival_step), 0)
    return state.replace(arrival_step=arrival_step), arrived


def count_goals(state: EnvState, counted: jax.Array) -> EnvState:
    """Adds ``counted [N]`` bool to ``goals_reached`` and restarts those agents' ``steps_since_goal``."""
    return state.replace(
        goals_reached=state.goals_reached + counted,
        steps_since_goal=jnp.where(counted, 0, state.steps_since_goal + 1),
    )


def advance(
    config: EnvConfig, key: jax.Array, params: EnvParams, state: EnvState, reached: jax.Array
) -> tuple[EnvState, GoalEvents]:
    """The task's goal bookkeeping for one step, after the move.

    Args:
      config: selects the task.
      key: PRNG key (sampled ``lmapf`` goals only).
      params: map constants.
      state: the state after the move (``time`` already counts this step).
      reached: ``[N]`` bool from :func:`reached_goals` on the pre-step goals.
    Returns:
      ``(state, events)``: goals, phases, orders and goal counters advanced; see :class:`GoalEvents`.
    """
    none = jnp.zeros_like(reached)
    if config.task == "mapd":
        state, picked, delivered = advance_mapd(config, params, state, reached)
        events = GoalEvents(picked=picked, final=delivered, delivered=delivered, counted=reached)
    elif config.task == "lmapf":
        state = advance_lmapf(key, params, state, reached)
        events = GoalEvents(picked=None, final=reached, delivered=none, counted=reached)
    else:
        state, arrived = advance_mapf(state, reached)
        events = GoalEvents(picked=None, final=arrived, delivered=none, counted=arrived)
    return count_goals(state, events.counted), events


def termination(config: EnvConfig, state: EnvState, reached: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(terminated [] bool, truncated [] bool)`` after a step.

    ``truncated``: the step limit (a time limit: learners bootstrap through it). ``terminated``:
    ``mapf`` only, every agent on its goal (``reached [N]`` bool); lifelong modes never end.
    """
    truncated = state.time >= config.max_steps
    terminated = jnp.all(reached) if config.task == "mapf" else jnp.array(False)
    return terminated, truncated
