"""A trained policy (greedy, sampled) beside the PIBT expert on the same instances::

    report = compare_with_expert(config, params, Instances(agents=64, steps=512, episodes=4))
    report["greedy"]["throughput"], report["expert"]["throughput"], report["fraction_of_expert"]

Every rollout is :func:`env.rollout.make_evaluation` (one episode per instance key), so the
policy and the expert face the same starts, goals and order streams by construction.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import jax
import numpy as np

from env.environment import Environment
from env.maps import GridMap
from env.observation import make_observation_tables
from env.rollout import make_evaluation
from experts.registry import make_policy
from separ_jax.config import TrainConfig
from separ_jax.model.api import SeparModel
from separ_jax.policy import SeparPolicy


def separ_policy(config: TrainConfig, env: Environment, mode: str) -> SeparPolicy:
    """The trained network of ``config`` as an evaluation policy for ``env`` (``greedy`` or
    ``sample``), decoding in the order it was trained with."""
    model = SeparModel(config.model.model_config(config.env.fov))
    return SeparPolicy(model, env.num_agents, config.env.fov, order=config.loss.order, mode=mode)


@dataclasses.dataclass(frozen=True)
class Instances:
    """The episodes an evaluation plays; ``None`` fields take the training config's value.

    Attributes:
      grid_map: the map (default: the training map). agents: N. steps: T, the episode length.
      episodes: B instances, the keys of ``seed`` (:func:`env.rollout.reset_episodes`).
      task, collision, max_goal_cells: :class:`env.types.EnvConfig`'s.
    """

    grid_map: Optional[GridMap] = None
    agents: Optional[int] = None
    steps: Optional[int] = None
    episodes: int = 4
    seed: int = 0
    task: Optional[str] = None
    collision: Optional[str] = None
    max_goal_cells: Optional[int] = None

    def environment(self, config: TrainConfig) -> Environment:
        """The environment of these instances for a policy trained with ``config``."""
        from env.map_specs import load_map

        grid_map = self.grid_map if self.grid_map is not None else load_map(config.env.map)
        changes = {"num_agents": self.agents, "max_steps": self.steps, "task": self.task,
                   "collision": self.collision, "max_goal_cells": self.max_goal_cells}
        env_config = dataclasses.replace(config.env.env_config(), **{k: v for k, v in changes.items() if v is not None})
        return Environment(grid_map, env_config)


def half_marks(steps: int) -> tuple[int, ...]:
    """The mark of :func:`env.rollout.make_evaluation` that splits a T-step episode in halves."""
    return (steps // 2,) if steps >= 2 else ()


def split_halves(metrics: dict, steps: int) -> dict:
    """``metrics`` (``[B]`` per name, from an evaluation with :func:`half_marks`) without its
    ``NAME@t`` entries, plus ``throughput_first_half`` / ``throughput_second_half`` ``[B]``: goals
    reached per step over steps ``[0, T//2)`` and ``[T//2, T)`` (so a planner that freezes
    part-way shows it; the whole-episode ``throughput`` is the env's own)."""
    out = {k: v for k, v in metrics.items() if "@" not in k}
    if steps >= 2:
        half = steps // 2
        first = np.asarray(metrics[f"goals_reached@{half}"], np.float64)
        out["throughput_first_half"] = first / half
        out["throughput_second_half"] = (np.asarray(metrics["goals_reached"], np.float64) - first) / (steps - half)
    return out


def _timed(run, params, env_params, tables, keys, steps: int) -> dict:
    """Episode means of ``run``'s metrics (with :func:`split_halves`) and ``ms_per_step`` (wall
    clock after a compiling run)."""
    jax.block_until_ready(run(params, env_params, tables, keys)[0])
    t0 = time.perf_counter()
    metrics = jax.device_get(run(params, env_params, tables, keys)[0])
    seconds = time.perf_counter() - t0
    out = {k: float(np.mean(v)) for k, v in split_halves(metrics, steps).items()}
    out["ms_per_step"] = 1000.0 * seconds / steps
    return out


def compare_with_expert(config: TrainConfig, params, instances: Instances = Instances(), sampled: bool = True) -> dict:
    """The policy greedy (and, with ``sampled``, sampling) and the PIBT expert on ``instances``.

    Returns ``{"greedy", "sampled", "expert": metrics, "fraction_of_expert": x, "instances": ...}``
    where metrics are the env's episode metrics averaged over episodes (``throughput``,
    ``deliveries_per_step``, ``collisions``, ...) plus ``ms_per_step``, and x = greedy throughput
    / expert throughput. ``sampled=False`` leaves out ``"sampled"`` (one compile less).
    """
    env = instances.environment(config)
    steps = env.config.max_steps
    tables = make_observation_tables(env)
    keys = jax.random.split(jax.random.PRNGKey(instances.seed), instances.episodes)
    modes = {"greedy": "greedy", **({"sampled": "sample"} if sampled else {})}
    marks = half_marks(steps)
    report = {name: _timed(make_evaluation(env, separ_policy(config, env, mode), marks=marks), params, env.params,
                           tables, keys, steps)
              for name, mode in modes.items()}
    report["expert"] = _timed(make_evaluation(env, make_policy("pibt", env), marks=marks), None, env.params, None,
                              keys, steps)
    expert_tp = report["expert"]["throughput"]
    report["fraction_of_expert"] = report["greedy"]["throughput"] / expert_tp if expert_tp > 0 else 0.0
    report["instances"] = {"map": env.grid_map.name, "agents": env.num_agents, "steps": steps,
                           "task": env.config.task, "episodes": instances.episodes, "seed": instances.seed}
    return report
