"""Rewards (SPEC §3.5), as pure functions of one step's events.

The *individual* reward R_i of an agent per step is ``config.step_penalty`` (moving or
staying), plus ``config.collision_penalty`` when its move was ``blocked``, plus the goal reward
of ``config.goal_reward`` (:data:`GOAL_REWARD_VALUES`; a ``mapf``/``lmapf`` goal is worth the
drop-off reward). ``config.reward_mode`` then shapes what each agent is trained on
(:func:`shape_rewards`). Everything is float32 ``[N]``; add leading axes by ``jax.vmap``.
:func:`step_rewards` is exactly what :meth:`env.Environment.step` returns.
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from env.types import EnvConfig

GOAL_REWARD_VALUES = {"split": (5.0, 5.0), "final": (0.0, 10.0)}
"""(pickup, drop-off) reward of each ``EnvConfig.goal_reward`` scheme."""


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

    ``individual``: R_i; ``global``: mean_j R_j for every agent (the scale does not grow with
    N); ``partial`` (the paper's formula): ``alpha R_i + (1 - alpha) (sum_j R_j - R_i)``,
    ``alpha = config.reward_alpha``. Returns ``[N]`` float32.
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
