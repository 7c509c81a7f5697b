"""Evaluating a trained policy (greedy or sampled) beside the PIBT expert on the same instances.

Every rollout here is :func:`env.rollout.make_evaluation` (one episode per instance key, no
auto-reset), so the policy and the expert face the same instances by construction: the same
keys give the same starts, goals and order streams (:func:`env.rollout.reset_episodes`).

:func:`compare_with_expert` runs ``episodes`` environments in parallel for one episode with
the policy acting greedily, then sampling (decoding in the order the policy was trained with),
then with the PIBT expert, and returns the env's episode metrics averaged over episodes plus
wall-clock milliseconds per env-step (after compilation).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from env.environment import Environment
from env.maps import GridMap
from env.observation import make_observation_tables
from env.rollout import make_evaluation
from experts.policies import PIBTPolicy
from separ_jax.config import TrainConfig
from separ_jax.model.api import SeparModel
from separ_jax.model.config import make_config
from separ_jax.policy import SeparPolicy


def separ_policy(config: TrainConfig, env: Environment, mode: str) -> SeparPolicy:
    """The trained network of ``config`` as an evaluation policy (``greedy`` or ``sample``),
    decoding in the order it was trained with."""
    model = SeparModel(config.model.model_config(config.env.fov))
    return SeparPolicy(model, env.num_agents, config.env.fov, order=config.loss.order, mode=mode)


def policy_rollout(config: TrainConfig, env: Environment, greedy: bool):
    """``run(params, env_params, tables, keys [B]) -> metrics`` of the trained policy: one
    episode per key, metrics ``[B]`` per name (see :meth:`Environment.metrics`).

    ``run`` is :func:`env.rollout.make_evaluation`'s host loop over jitted chunks (memory does
    not grow with the episode length), so call it directly; do not wrap it in ``jax.jit``. Its
    programs are compiled on the first call and reused by later ones; the batch is ``keys``'s
    length."""
    evaluation = make_evaluation(env, separ_policy(config, env, "greedy" if greedy else "sample"))
    return lambda params, env_params, tables, keys: evaluation(params, env_params, tables, keys)[0]


def expert_rollout(env: Environment):
    """``run(env_params, keys [B]) -> metrics`` of PIBT, one episode per key (a chunked host
    loop like :func:`policy_rollout`'s: call it directly, not under ``jax.jit``)."""
    evaluation = make_evaluation(env, PIBTPolicy(env.num_agents))
    return lambda env_params, keys: evaluation(None, env_params, None, keys)[0]


def _timed(run, *args, steps: int) -> dict:
    jax.block_until_ready(run(*args))  # compile (and warm caches)
    t0 = time.perf_counter()
    metrics = jax.device_get(run(*args))
    seconds = time.perf_counter() - t0
    out = {k: float(np.mean(v)) for k, v in metrics.items()}
    out["ms_per_step"] = 1000.0 * seconds / steps
    return out


def compare_with_expert(config: TrainConfig, params, grid_map: GridMap | None = None, agents: int | None = None,
                        steps: int | None = None, episodes: int = 4, seed: int = 0, task: str | None = None,
                        collision: str | None = None, max_goal_cells: int | None = None,
                        sampled: bool = True) -> dict:
    """The policy (greedy and, with ``sampled``, sampled) and the PIBT expert on the same instances.

    Instances are the ``episodes`` keys of ``seed`` (:func:`env.rollout.reset_episodes`).
    Defaults: the training map, agent count, episode length, task, collision rule and goal-set
    bound (``max_goal_cells``, where :class:`env.types.EnvConfig` has it). Returns
    ``{"greedy": metrics, "sampled": metrics, "expert": metrics, "fraction_of_expert": x}``
    where metrics hold ``throughput, deliveries_per_step, collisions, ms_per_step`` (episode
    means) and x = greedy throughput / expert throughput. With ``sampled=False`` there is no
    ``"sampled"`` entry: the end-of-training report of ``separ train`` skips it, saving one
    compile (~15 s of the CPU demo).
    """
    from env.map_specs import load_map

    grid_map = grid_map if grid_map is not None else load_map(config.env.map)
    env_cfg = dataclasses.replace(config.env.env_config(), num_agents=agents or config.env.num_agents,
                                  max_steps=steps or config.env.max_steps, **({"task": task} if task else {}),
                                  **({"collision": collision} if collision else {}),
                                  **({"max_goal_cells": max_goal_cells} if max_goal_cells is not None else {}))
    env = Environment(grid_map, env_cfg)
    tables = make_observation_tables(env)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    report = {"greedy": _timed(policy_rollout(config, env, True), params, env.params, tables, keys,
                               steps=env_cfg.max_steps)}
    if sampled:
        report["sampled"] = _timed(policy_rollout(config, env, False), params, env.params, tables, keys,
                                   steps=env_cfg.max_steps)
    report["expert"] = _timed(expert_rollout(env), env.params, keys, steps=env_cfg.max_steps)
    expert_tp = report["expert"]["throughput"]
    report["fraction_of_expert"] = report["greedy"]["throughput"] / expert_tp if expert_tp > 0 else 0.0
    report["instances"] = {"map": grid_map.name, "agents": env_cfg.num_agents, "steps": env_cfg.max_steps,
                           "task": env_cfg.task, "episodes": episodes, "seed": seed}
    return report
