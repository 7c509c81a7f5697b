"""Typed containers of the environment: static config, device constants, state, step info.

``EnvConfig`` is static (frozen, hashable: it selects code paths and shapes). ``EnvParams``
holds the map constants as device arrays, built once per map; ``EnvState`` is the per-episode
state. Both are pytrees, so ``jax.vmap`` over states (and over params of same-shaped maps)
gives batched environments.

Names used across :mod:`env`: N = ``num_agents``; ``key`` a JAX PRNG key; ``blocked`` (``[N]``
bool) the moves refused in one step (obstacle, map edge, vertex or swap conflict);
``collisions`` the count of blocked moves (the ``EnvState`` counter and the metric).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import numpy as np
from flax import struct

# One place knows the action encoding (SPEC §3.4): UP = row - 1.
NOOP, LEFT, RIGHT, UP, DOWN = 0, 1, 2, 3, 4
NUM_ACTIONS = 5
ACTION_NAMES = ("NOOP", "LEFT", "RIGHT", "UP", "DOWN")
# [5, 2] (d_row, d_col) per action.
ACTION_DELTAS = np.array([[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]], dtype=np.int32)

# Working states of an agent. In ``mapf``/``lmapf`` every agent is heading to a final goal, which
# is the drop-off's role in MAPD (it is worth the drop-off reward), so it is DROPPING throughout.
IDLE, PICKING, DROPPING = 0, 1, 2

TASKS = ("mapf", "lmapf", "mapd")
COLLISION_RULES = ("stay", "pogema_soft")
REWARD_MODES = ("individual", "global", "partial")
GOAL_REWARDS = ("split", "final")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static configuration of an environment (hashable; one compiled step per value).

    Attributes:
      num_agents: N, agents per environment.
      max_steps: episode length in steps (lifelong modes always run this long; ``mapf`` ends
        earlier when every agent is on its goal).
      task: ``mapf`` (one goal each), ``lmapf`` (a new goal on arrival) or ``mapd`` (orders).
      collision: ``stay`` (SPEC §3.4: every agent of a conflict stays) or ``pogema_soft``
        (POGEMA's ``soft`` rule: among several movers into one cell the lowest index moves).
      reward_mode: ``individual`` (R_i), ``global`` (every agent gets the *mean* of R_j over
        agents, so the scale does not grow with N) or ``partial``
        (alpha R_i + (1 - alpha) sum_{j != i} R_j, the paper's formula).
      reward_alpha: alpha of the ``partial`` mode.
      goal_reward: ``split`` (+5 pickup, +5 drop-off) or ``final`` (0 pickup, +10 drop-off);
        a ``mapf``/``lmapf`` goal is worth the drop-off reward (the numbers live in
        :mod:`env.rewards`).
      step_penalty: reward per agent per step, moving or staying.
      collision_penalty: added for an agent whose move was blocked (obstacle, map edge, conflict).
      order_rate: seeded MAPD order stream: new orders released per step (fractions
        accumulate); 0 releases an unlimited backlog, so a free agent always finds an order.
      initial_orders: seeded stream with ``order_rate > 0``: orders released at step 0.
      max_goal_cells: bound G on the goal set of ``mapf``/``lmapf`` with sampled goals (the
        ``[G, H, W]`` distance table grows with G). 0 keeps every goal-eligible cell; a positive
        value keeps that many, spread evenly by a fixed rule (:func:`env.analysis.spread_cells`),
        so a map and a value always give the same goal set. Instances with their own goals and
        ``mapd`` ignore it; ``mapf`` needs 0 or at least ``num_agents`` (checked by
        :class:`env.environment.Environment`).
    """

    num_agents: int = 8
    max_steps: int = 256
    task: str = "mapd"
    collision: str = "stay"
    reward_mode: str = "individual"
    reward_alpha: float = 0.5
    goal_reward: str = "split"
    step_penalty: float = -0.3
    collision_penalty: float = -2.0
    order_rate: float = 0.0
    initial_orders: int = 0
    max_goal_cells: int = 0

    def __post_init__(self):
        from env.errors import InputError

        checks = (
            (self.task in TASKS, f"task {self.task!r} is not one of {', '.join(TASKS)}"),
            (self.collision in COLLISION_RULES, f"collision {self.collision!r} is not one of {', '.join(COLLISION_RULES)}"),
            (self.reward_mode in REWARD_MODES, f"reward_mode {self.reward_mode!r} is not one of {', '.join(REWARD_MODES)}"),
            (self.goal_reward in GOAL_REWARDS, f"goal_reward {self.goal_reward!r} is not one of {', '.join(GOAL_REWARDS)}"),
            (isinstance(self.num_agents, int) and self.num_agents >= 1, f"num_agents must be a positive integer, got {self.num_agents!r}"),
            (isinstance(self.max_steps, int) and self.max_steps >= 1, f"max_steps must be a positive integer, got {self.max_steps!r}"),
            (0.0 <= self.reward_alpha <= 1.0, f"reward_alpha must be in [0, 1], got {self.reward_alpha}"),
            (self.order_rate >= 0.0, f"order_rate must be >= 0, got {self.order_rate}"),
            (self.initial_orders >= 0, f"initial_orders must be >= 0, got {self.initial_orders}"),
            (
                isinstance(self.max_goal_cells, (int, np.integer)) and not isinstance(self.max_goal_cells, bool)
                and self.max_goal_cells >= 0,
                f"max_goal_cells must be an integer >= 0 (0 = every eligible cell), got {self.max_goal_cells!r}",
            ),
        )
        for ok, message in checks:
            if not ok:
                raise InputError(f"env config: {message}")


@struct.dataclass
class EnvParams:
    """Map constants on device, built once per map/instance by :class:`env.Environment`.

    G is the size of the goal set (every cell an agent can be sent to), S the start cells.
    Optional fields are ``None`` when the task does not use them (``None`` is an empty pytree).
    """

    obstacles: jax.Array  # [H, W] bool, True = blocked
    goal_cells: jax.Array  # [G, 2] int32 (row, col) of the goal set
    cell_goal: jax.Array  # [H, W] int32 goal-set index of a cell, -1 if not a goal cell
    start_cells: jax.Array  # [S, 2] int32 cells random starts are drawn from
    pickup_ids: jax.Array  # [P] int32 goal-set indices of pickup cells (mapd), may be empty
    dropoff_ids: jax.Array  # [D] int32 goal-set indices of drop-off cells (mapd), may be empty
    distances: Optional[jax.Array] = None  # [G, H, W] int32 BFS steps from goal g; UNREACHABLE
    fixed_starts: Optional[jax.Array] = None  # [N, 2] int32, an instance's starts
    goal_sequences: Optional[jax.Array] = None  # [N, L] int32 goal-set ids, an instance's goals
    goal_sequence_lengths: Optional[jax.Array] = None  # [N] int32, valid entries per row
    order_pickups: Optional[jax.Array] = None  # [K] int32 goal-set ids (order file)
    order_dropoffs: Optional[jax.Array] = None  # [K] int32 goal-set ids (order file)
    order_release: Optional[jax.Array] = None  # [K] int32 release step, non-decreasing


@struct.dataclass
class EnvState:
    """The state of one environment (add a leading axis for a batch).

    ``goals`` holds goal-set indices (see ``EnvParams.goal_cells``); an IDLE agent has -1.
    Counters are cumulative over the episode.
    """

    positions: jax.Array  # [N, 2] int32 (row, col)
    goals: jax.Array  # [N] int32 goal-set id of the current goal, -1 when IDLE
    phases: jax.Array  # [N] int32 IDLE / PICKING / DROPPING
    orders: jax.Array  # [N] int32 order id being served, -1 when none (mapd)
    sequence_index: jax.Array  # [N] int32 position in the goal sequence (lmapf replay)
    orders_assigned: jax.Array  # [] int32 orders handed to agents so far
    order_key: jax.Array  # PRNG key of the seeded order stream
    time: jax.Array  # [] int32 steps taken
    steps_since_goal: jax.Array  # [N] int32 steps since the agent last reached a goal
    arrival_step: jax.Array  # [N] int32 mapf: step it arrived on its goal and stayed, 0 if off
    goals_reached: jax.Array  # [N] int32 goals reached (pickups and drop-offs in mapd)
    deliveries: jax.Array  # [N] int32 completed orders (mapd)
    collisions: jax.Array  # [N] int32 blocked moves so far (the collision count)


@struct.dataclass
class StepInfo:
    """What happened in one step, per agent (``[N]``) and per environment (``[]``)."""

    blocked: jax.Array  # [N] bool move refused this step (obstacle, edge, vertex or swap conflict)
    reached_goal: jax.Array  # [N] bool reached its current goal this step
    delivered: jax.Array  # [N] bool completed an order this step (mapd)
    terminated: jax.Array  # [] bool mapf: every agent on its goal
    truncated: jax.Array  # [] bool the step limit was reached (a time limit, not a terminal)
