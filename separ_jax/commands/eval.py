"""``separ eval``: run a policy on a map and report throughput, collisions and speed (SPEC §6).

    separ eval --policy expert --map warehouse_small --agents 64 --steps 256 [--task mapd]
               [--collision stay] [--seed 0] [--episodes 1] [--json]
    separ eval --checkpoint pretrained:warehouse_small --map warehouse_small --agents 64

``--policy`` is any planner of :mod:`experts.registry` (``expert`` is PIBT) with the registry's
budgets, refused in one line for a task it does not support; ``--checkpoint DIR|FILE|pretrained:NAME``
is a trained policy, evaluated greedy and sampled beside the expert on the same instances
(:func:`separ_jax.evaluate.compare_with_expert`). Either is rolled out by
:func:`env.rollout.make_evaluation` (``--episodes`` environments in parallel, one episode each on
the instances of ``--seed``, chunks of at most 1,024 steps, so memory does not grow with
``--steps``).

Reported (means over episodes): ``throughput`` (goals reached per step; MAPD counts pickups and
drop-offs), ``deliveries_per_step``, ``collisions`` (blocked moves per episode), ``ms_per_step``
(wall-clock milliseconds per environment step after compilation: rollout time / (steps ×
episodes)), and for ``mapf`` ``success`` (fraction of episodes with every agent on its goal),
``soc`` and ``makespan``.
"""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from separ_jax.commands.env_args import (RANGES, add_env_arguments, check_agent_slots, check_count, check_env_args,
                                        env_config_from_args, ranged_help)

if TYPE_CHECKING:
    from env.types import EnvConfig


def _policy_choices():
    """The planners of :mod:`experts.registry` and their aliases (read at each use)."""
    from experts.registry import NameView

    return NameView(aliases=True)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate a policy (a planner or a trained checkpoint) on a map",
        description=("Roll out a policy (a registered planner or a trained checkpoint) on a map and report "
                     "throughput, deliveries per step, collisions and ms per env-step; for mapf also "
                     "success, sum of costs and makespan."),
    )
    # The policy source: a named baseline or a trained checkpoint, never both.
    source = p.add_mutually_exclusive_group()
    source.add_argument("--policy", choices=_policy_choices(), default=None, metavar="PLANNER",
                        help="a planner of experts/registry.py: %(choices)s (expert = pibt; default: expert)")
    source.add_argument("--checkpoint", metavar="DIR|FILE",
                        help="a trained policy (run directory or checkpoint file): evaluated greedy and "
                             "sampled, beside the expert, on the same instances")
    add_env_arguments(p, map_default=None, agents_default=None, steps_default=None,
                      seed_help="PRNG seed of starts, goals and orders")
    p.add_argument("--episodes", type=int, default=1, metavar="B",
                   help=ranged_help("episodes run in parallel; agents x episodes <= 2^20", *RANGES["episodes"], 1))
    p.add_argument("--guidance", metavar="FILE.npz",
                   help="--policy pibt_guidance_graph: its guidance graph (python -m experts.guidance; "
                        "default: crisscross lanes)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(run=run)


def check_args(args: argparse.Namespace) -> None:
    """Every count against its range (:data:`separ_jax.commands.env_args.RANGES`), before any
    map, checkpoint or jax work."""
    check_env_args(args)
    check_count("--episodes", args.episodes, *RANGES["episodes"])
    check_agent_slots(args.agents, args.episodes, "--episodes")
    from env.errors import InputError

    if getattr(args, "policy", None):
        from experts.registry import check_task

        try:
            spec = check_task(args.policy, args.task)
        except InputError as e:
            raise InputError(f"--policy {e}") from None
        if getattr(args, "guidance", None) and "guidance" not in spec.budgets:
            raise InputError(f"--guidance: planner {args.policy} reads no guidance graph (pibt_guidance_graph does)")
    elif getattr(args, "guidance", None):
        raise InputError("--guidance: needs --policy pibt_guidance_graph")


def run(args: argparse.Namespace) -> int:
    check_args(args)
    if args.checkpoint:
        return _run_checkpoint(args)
    policy = args.policy or "expert"
    options = {"guidance": args.guidance} if args.guidance else {}
    report = evaluate_baseline(policy, args.map, env_config_from_args(args), args.seed, args.episodes, options)
    if args.json:
        print(json.dumps(report))
        return 0
    lines = [
        f"policy          {report['policy']}",
        f"map             {report['map']} ({report['height']} x {report['width']})",
        f"task            {report['task']}, {report['agents']} agents, {report['steps']} steps, "
        f"{report['episodes']} episode(s), collision {report['collision']}, seed {report['seed']}",
        f"throughput      {report['throughput']:.4f} goals/step",
        *([f"halves          {report['throughput_first_half']:.4f} / {report['throughput_second_half']:.4f} goals/step "
           f"(first / second half of the episode)"] if "throughput_first_half" in report else []),
        f"deliveries      {report['deliveries_per_step']:.4f} per step",
        f"collisions      {report['collisions']:g} per episode",
    ]
    if report["task"] == "mapf":
        lines += [
            f"success         {report['success']:.3f}",
            f"soc             {report['soc']:g}",
            f"makespan        {report['makespan']:g}",
        ]
    lines += [
        f"ms/step         {report['ms_per_step']:.4f} (per env-step, after {report['compile_s']:.1f} s compile)",
    ]
    print("\n".join(lines))
    return 0


def evaluate_baseline(policy: str, map_spec: str, config: EnvConfig, seed: int = 0, episodes: int = 1,
                      options: dict | None = None) -> dict:
    """Rolls out planner ``policy`` (a name of :mod:`experts.registry`) and returns the report
    (see the module docstring).

    Args:
      policy: a registered planner (or ``expert``). map_spec: a map spec (``env.map_specs.load_map``).
      config: the :class:`env.types.EnvConfig` of the episodes (agents N, steps T, task, ...).
      seed: PRNG seed of the instances. episodes: B episodes run in parallel.
      options: the planner's options over its registry budgets (e.g. ``guidance``).
    Raises:
      InputError: bad map, a task the map cannot host or the planner does not support.
    """
    import time

    import jax
    import numpy as np

    from env.environment import Environment
    from env.map_specs import load_map
    from env.rollout import make_evaluation
    from experts.registry import make_policy

    agents, steps, task = config.num_agents, config.max_steps, config.task
    grid_map = load_map(map_spec)
    env = Environment(grid_map, config)
    from separ_jax.evaluate import half_marks, split_halves

    evaluation = make_evaluation(env, make_policy(policy, env, **(options or {})), steps, marks=half_marks(steps))
    run = lambda params, keys: evaluation(None, params, None, keys)[:2]  # (metrics, done_step)
    keys = jax.random.split(jax.random.key(seed), episodes)
    t0 = time.perf_counter()
    jax.block_until_ready(run(env.params, keys))  # compile (and one warm run)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics, done_step = jax.block_until_ready(run(env.params, keys))
    seconds = time.perf_counter() - t0
    metrics = split_halves(jax.device_get(metrics), steps)
    steps_done = np.asarray(done_step, np.float64)  # mapf may end early
    report = {
        "policy": policy, "map": grid_map.name, "height": grid_map.height, "width": grid_map.width,
        "task": task, "agents": agents, "steps": steps, "episodes": episodes, "collision": config.collision,
        "seed": seed,
        "throughput": float(np.mean(np.asarray(metrics["goals_reached"]) / steps_done)),
        "deliveries_per_step": float(np.mean(np.asarray(metrics["deliveries"]) / steps_done)),
        "collisions": float(np.mean(metrics["collisions"])),
        "blocked_per_agent_step": float(np.mean(np.asarray(metrics["collisions"]) / (steps_done * agents))),
        "ms_per_step": 1000.0 * seconds / (steps * episodes),
        **({"throughput_first_half": float(np.mean(metrics["throughput_first_half"])),
            "throughput_second_half": float(np.mean(metrics["throughput_second_half"]))} if steps >= 2 else {}),
        "compile_s": compile_s,
    }
    if task == "mapf":
        report.update(
            success=float(np.mean(metrics["success"])),
            soc=float(np.mean(metrics["soc"])),
            makespan=float(np.mean(metrics["makespan"])),
        )
    return report


def _run_checkpoint(args: argparse.Namespace) -> int:
    """``--checkpoint``: the trained policy (greedy, sampled) and the expert on the same instances."""
    from env.map_specs import load_map
    from separ_jax.policy_io import load_policy
    from separ_jax.evaluate import Instances, compare_with_expert

    check_args(args)
    config, params = load_policy(args.checkpoint)
    instances = Instances(grid_map=load_map(args.map), agents=args.agents, steps=args.steps, episodes=args.episodes,
                          seed=args.seed, task=args.task, collision=args.collision,
                          max_goal_cells=args.max_goal_cells or None)  # 0: the checkpoint's own
    report = compare_with_expert(config, params, instances)
    if args.json:
        print(json.dumps(report))
        return 0
    for name in ("greedy", "sampled", "expert"):
        r = report[name]
        print(f"{name:8s} throughput {r['throughput']:.4f} goals/step | deliveries {r['deliveries_per_step']:.4f}/step | "
              f"collisions {r['collisions']:g} ({r['blocked_per_agent_step']:.4f} per agent-step) | "
              f"{r['ms_per_step']:.3f} ms/step")
    print(f"greedy / expert throughput: {report['fraction_of_expert']:.3f}")
    return 0

