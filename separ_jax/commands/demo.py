"""``separ demo``: build a map, run the environment with random actions, print throughput.

A first thing to run on a fresh machine: it exercises map loading, the environment's jitted,
vmapped rollout, and reports how fast it runs here. Instances can come from a POGEMA scenario
(``--scenario FILE.yaml --scenario-map NAME``) and MAPD orders from a CSV file (``--orders``).
"""

from __future__ import annotations

import argparse
import json
import time

from separ_jax.commands.env_args import (RANGES, add_env_arguments, check_agent_slots, check_count, check_env_args,
                                        env_config_from_args, ranged_help)


def register(subparsers) -> None:
    """Adds ``demo`` and its arguments to the ``separ`` subparsers."""
    p = subparsers.add_parser("demo", help="run the environment with random actions and print throughput",
                              description=__doc__.split("\n\n")[0])
    add_env_arguments(p, map_default="warehouse_small", agents_default=64, steps_default=256,
                      seed_help="PRNG seed of starts, goals, orders and the random actions")
    p.add_argument("--batch", type=int, default=16, metavar="B",
                   help=ranged_help("environments run in parallel; agents x batch <= 2^20", *RANGES["batch"], 16))
    p.add_argument("--orders", metavar="CSV", help="MAPD order file (pickup_row,pickup_col,drop_row,drop_col[,release])")
    p.add_argument("--scenario", metavar="YAML", help="POGEMA *-scenarios.yaml to take starts and goals from")
    p.add_argument("--scenario-map", metavar="NAME", help="map name of the scenario entry (its maps.yaml sits beside it)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Runs the demo (one compile, then one timed batch of rollouts); prints text or JSON, returns 0."""
    # The counts first: before importing jax, and before the scenario, which reads --agents.
    check_env_args(args)
    check_count("--batch", args.batch, *RANGES["batch"])
    check_agent_slots(args.agents, args.batch, "--batch")

    import jax
    import jax.numpy as jnp

    from env.environment import Environment
    from env.errors import InputError
    from env.map_specs import load_map
    from env.orders import load_orders_csv
    from env.scenarios import pogema_instance

    instance = None
    if args.scenario:
        if not args.scenario_map:
            raise InputError("--scenario needs --scenario-map NAME")
        grid_map, instance = pogema_instance(args.scenario, args.scenario_map, args.seed, args.agents)
    else:
        grid_map = load_map(args.map)
    orders = load_orders_csv(args.orders, grid_map) if args.orders else None
    config = env_config_from_args(args)
    env = Environment(grid_map, config, instance=instance, orders=orders, distances=False)

    from env.rollout import make_evaluation
    from experts.registry import make_policy

    evaluation = make_evaluation(env, make_policy("random", env), args.steps)

    def rollout(params, key):  # the batch's instances are the episode keys of one key
        return evaluation(None, params, None, jax.random.split(key, args.batch))[0]

    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    jax.block_until_ready(rollout(env.params, key))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    metrics = jax.block_until_ready(rollout(env.params, jax.random.fold_in(key, 1)))
    seconds = time.perf_counter() - t0
    agent_steps = args.batch * args.steps * args.agents
    out = {
        "map": grid_map.name, "height": grid_map.height, "width": grid_map.width, "agents": args.agents,
        "task": args.task, "batch": args.batch, "steps": args.steps,
        "agent_steps_per_s": agent_steps / seconds, "compile_s": compile_s,
        "throughput": float(jnp.mean(metrics["throughput"])),
        "deliveries_per_step": float(jnp.mean(metrics["deliveries_per_step"])),
        "collisions_per_step": float(jnp.mean(metrics["collisions"])) / args.steps,
        "backend": jax.default_backend(),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{out['map']} ({out['height']}x{out['width']}), {args.agents} agents, task {args.task}, "
          f"{args.batch} envs x {args.steps} steps of random actions")
    print(f"  {out['agent_steps_per_s']:,.0f} agent-steps/s on {out['backend']} (compile {compile_s:.1f} s)")
    print(f"  throughput {out['throughput']:.3f} goals/step, {out['deliveries_per_step']:.3f} deliveries/step, "
          f"{out['collisions_per_step']:.1f} blocked moves/step (random actions)")
    return 0
