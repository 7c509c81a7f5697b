"""Rewards (SPEC §3.5), as pure functions of one step's events.

Per agent per step:

* ``config.step_penalty`` (-0.3) for moving or staying;
* ``config.collision_penalty`` (-2) more when its move was ``blocked`` (refused: obstacle, map
  edge, vertex or swap conflict);
* on reaching a goal, by ``config.goal_reward``: ``split`` pays +5 for a pickup and +5 for a
  drop-off, ``final`` pays 0 for a pickup and +10 for a drop-off. A ``mapf``/``lmapf`` goal is
  a final goal: it is worth the drop-off reward.

That is the *individual* reward R_i; ``config.reward_mode`` then shapes what each agent is
trained on: ``individual`` (R_i), ``global`` (every agent gets the *mean* of R_j over agents, so
the reward scale does not grow with ``num_agents``) or ``partial``
(``alpha R_i + (1 - alpha) sum_{j != i} R_j``, the paper's formula, ``alpha = config.reward_alpha``).

Everything is float32 ``[num_agents]`` (``[N]``); add leading axes by ``jax.vmap``. The
composition :func:`step_rewards` is exactly what :meth:`env.Environment.step` returns.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from env.types import EnvConfig

# (pickup, drop-off) reward of each ``EnvConfig.goal_reward`` scheme.
GOAL_REWARD_VALUES = {"split": (5.0, 5.0), "final": (0.0, 10.0)}


def pickup_reward(config: EnvConfig) -> float:
    """Reward for reaching a pickup cell (``mapd``): 5 under ``split``, 0 under ``final``."""
    return GOAL_REWARD_VALUES[config.goal_reward][0]


def dropoff_reward(config: EnvConfig) -> float:
    """Reward for a drop-off (``mapd``) or any ``mapf``/``lmapf`` goal: 5 (``split``) or 10 (``final``)."""
    return GOAL_REWARD_VALUES[config.goal_reward][1]


def goal_rewards(config: EnvConfig, final: jax.Array, picked: Optional[jax.Array] = None) -> jax.Array:
    """Goal part of the individual reward.

    Args:
      config: selects ``split`` / ``final``.
      final: ``[N]`` bool, reached a final goal this step (a drop-off in ``mapd``, the goal in
        ``lmapf``, the first arrival in ``mapf``).
      picked: ``[N]`` bool, reached its pickup this step (``mapd``); ``None`` when the task has
        no pickups.
    Returns:
      ``[N]`` float32.
    """
    if picked is None:
        return dropoff_reward(config) * final
    return pickup_reward(config) * picked + dropoff_reward(config) * final


def individual_rewards(config: EnvConfig, blocked: jax.Array, goal_reward: jax.Array) -> jax.Array:
    """R_i: step cost + collision penalty for a ``blocked [N]`` bool move + ``goal_reward [N]``.

    Returns ``[N]`` float32.
    """
    # The sum's order is part of the contract: it fixes the float32 rounding.
    return (config.step_penalty + config.collision_penalty * blocked + goal_reward).astype(jnp.float32)


def shape_rewards(config: EnvConfig, individual: jax.Array) -> jax.Array:
    """The reward each agent is trained on, from the individual rewards ``[N]`` float32.

    ``individual``: R_i; ``global``: mean_j R_j for every agent; ``partial``:
    ``alpha R_i + (1 - alpha) (sum_j R_j - R_i)``. Returns ``[N]`` float32.
    """
    if config.reward_mode == "individual":
        return individual
    if config.reward_mode == "global":
        return jnp.broadcast_to(jnp.mean(individual), individual.shape)
    # sum_{j != i} R_j as the total minus one's own: O(N) rather than an N x N mask.
    total = jnp.sum(individual)
    return config.reward_alpha * individual + (1.0 - config.reward_alpha) * (total - individual)


def step_rewards(
    config: EnvConfig, blocked: jax.Array, final: jax.Array, picked: Optional[jax.Array] = None
) -> jax.Array:
    """One step's shaped reward ``[N]`` float32 from its events (all ``[N]`` bool).

    ``blocked``: move refused; ``final``: reached a final goal; ``picked``: reached a pickup
    (``mapd``, else ``None``). See :func:`goal_rewards`.
    """
    return shape_rewards(config, individual_rewards(config, blocked, goal_rewards(config, final, picked)))
