"""PIBT and LaCAM on the POGEMA mazes benchmark: one-shot success and sum of costs, lifelong throughput.

Setting (from the shared POGEMA evaluation data, ``../shared/maps/mazes``): the 128
``validation-mazes-seed-XXX`` maps, the scenario of seed 0 of each (explicit starts and goals
from ``02-mazes-{mapf,lmapf}-scenarios.yaml``, the first N agents), the environment settings of
``02-mazes-{mapf,lmapf}-eval-config.yaml`` through :func:`env.scenarios.pogema_env_config`
(128 steps, ``on_target: nothing`` -> ``mapf``, ``restart`` -> ``lmapf`` with the scenario's goal
sequences, ``collision_system: soft`` -> ``pogema_soft``), N = 8, 16, 32, 64 agents.

All maps of one (task, N) run as one vmapped, jitted rollout (maps padded with obstacles to a
common size, see :mod:`env.padding` and :mod:`experts.batching`; this does not change any move).

Planners (``--planner``, one or several of :mod:`experts.registry`'s; default ``pibt``):
  * ``pibt``: the one-step expert (:mod:`experts.pibt`) in the rollout;
    ``seconds_per_instance`` = the rollout's wall clock / maps (PIBT plans at every step).
    Every other planner but ``lacam`` (``pibt_swap``, ``random``) runs the same way.
  * ``lacam``: :mod:`experts.lacam`, one batched search over all maps (``jax.vmap`` of
    ``lacam.solve``, compiled ahead and timed alone: ``seconds_per_instance`` = that search's
    wall clock / maps, ``plan_s`` the whole batch), then the plans are executed in the env by the
    rollout (:class:`experts.policies.LaCAMPolicy` with ``planning=False``; PIBT where a map has
    no plan), so every metric is the env's own. The search's horizon is the episode: a node
    whose depth plus its makespan lower bound exceeds 128 is not expanded (a longer plan could
    not succeed; ``--lacam-depth-horizon``: only nodes at depth >= 128, the former rule), and
    the search restarts from the start after ``--lacam-restart-after`` stalled expansions
    (default 10; 0: never). Lifelong: the policy
    replans to the current goals every ``--replan-every`` steps inside the rollout
    (``seconds_per_instance`` = rollout wall clock / maps). LaCAM rows add ``planner_solved``
    (fraction of maps with a plan), ``planner_status`` (counts per status), ``iterations_max``,
    ``nodes_mean``.

Metrics per (task, N), means over maps:
  * one-shot: ``success`` (CSR: every agent on its goal at the end), ``isr`` (fraction of agents
    on their goal at the end), ``soc`` (sum over agents of the step at which each reached its
    goal and stayed, 128 for one that is not on it at the end), also over successful episodes
    only, and ``makespan`` (over successful episodes);
  * lifelong: ``throughput`` (goals reached per step, POGEMA's avg_throughput);
  * ``collisions``: blocked moves summed over all maps (PIBT plans conflict-free: 0).

    python benchmarks/pogema_suite.py [--json] [--agents 8 16 32 64] [--maps 128] [--tasks mapf lmapf]
                                      [--planner pibt lacam] [--lacam-iterations 2000] [--replan-every 16]
                                      [--lacam-restart-after 10] [--lacam-depth-horizon]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from benchmarks.machine_info import describe, machine

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
MAZES = REPO.parent / "shared" / "maps" / "mazes"


def run_setting(task: str, n: int, map_names: list[str], root: pathlib.Path, seed: int = 0, planner: str = "pibt",
                lacam_iterations: int = 2000, replan_every: int = 16, lacam_restart_after: int = 10,
                lacam_bound: bool = True) -> dict:
    """One (task, N, planner) over the maps: a vmapped rollout and its metrics. ``planner``: a
    name of :mod:`experts.registry` that supports ``task``."""
    import jax

    from env.environment import Environment
    from env.padding import pad_map
    from env.rollout import make_evaluation
    from env.scenarios import pogema_env_config, pogema_instance
    from experts.batching import stack_params
    from experts.registry import check_task, make_policy

    check_task(planner, task)

    prefix = f"02-mazes-{task}"
    config = pogema_env_config(str(root / f"{prefix}-eval-config.yaml"), n)
    t0 = time.perf_counter()
    loaded = [pogema_instance(str(root / f"{prefix}-scenarios.yaml"), name, seed, n) for name in map_names]
    h = max(g.height for g, _ in loaded)
    w = max(g.width for g, _ in loaded)
    envs = [Environment(pad_map(g, h, w), config, instance=inst) for g, inst in loaded]
    params = stack_params([e.params for e in envs])
    build_s = time.perf_counter() - t0

    steps = config.max_steps
    keys = jax.random.split(jax.random.key(seed), len(envs))  # the instances are the scenario's: only planners use it
    extra = {}
    if planner == "lacam":
        final, blocked, compile_s, run_s, seconds, extra = _run_lacam(envs[0], params, keys, task, steps,
                                                                       lacam_iterations, replan_every,
                                                                       lacam_restart_after, lacam_bound)
        metrics = jax.device_get(jax.vmap(envs[0].metrics)(final, params))
    else:  # the planner plans at every step of the rollout
        evaluation = make_evaluation(envs[0], make_policy(planner, envs[0]), steps, params_axis=0)
        run = lambda: evaluation(None, params, None, keys)[0]
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        metrics = jax.block_until_ready(run())
        run_s = seconds = time.perf_counter() - t0
        metrics = jax.device_get(metrics)
        blocked = int(np.asarray(metrics["collisions"]).sum())

    row = {"task": task, "agents": n, "planner": planner, "maps": len(envs), "steps": steps, "collisions": blocked,
           "build_s": build_s, "compile_s": compile_s, "run_s": run_s,
           "seconds_per_instance": seconds / len(envs),
           "ms_per_env_step": 1000.0 * run_s / (steps * len(envs)), **extra}
    if task == "mapf":
        success = np.asarray(metrics["success"], bool)
        soc = np.asarray(metrics["soc"], np.float64)
        row.update(
            success=float(success.mean()),
            isr=float((np.asarray(metrics["on_goal"]) / n).mean()),
            soc=float(soc.mean()),
            soc_success=float(soc[success].mean()) if success.any() else None,
            makespan_success=float(np.asarray(metrics["makespan"])[success].mean()) if success.any() else None,
            failed_maps=[name for name, ok in zip(map_names, success) if not ok],
        )
    else:
        row.update(throughput=float((np.asarray(metrics["goals_reached"]) / steps).mean()))
    return row


def _run_lacam(env, params, keys, task: str, steps: int, iterations: int, replan_every: int,
               restart_after: int = 10, bound: bool = True):
    """LaCAM on every map (see the module docstring): ``(final states, blocked moves, compile_s,
    run_s, planning seconds, extra row fields)``."""
    import jax
    import jax.numpy as jnp

    from env.rollout import make_rollout, reset_episodes
    from experts import lacam
    from experts.registry import make_policy

    one_shot = task == "mapf"
    # The plan buffer and the horizon are the episode's; one-shot: no search in the rollout (the
    # batched search below is timed alone), lifelong: a replan every ``replan_every`` steps.
    policy = make_policy("lacam", env, iterations=iterations, replan_every=replan_every, max_length=None,
                         horizon=steps, steps=steps, restart_after=restart_after, bound=bound,
                         planning=not one_shot)
    cfg = policy.config
    start, run_key = jax.jit(lambda p, k: reset_episodes(env, policy, k, p, 0))(params, keys)
    rollout = jax.jit(make_rollout(env, policy, steps, emit=lambda s: (jnp.sum(s.info.blocked, axis=-1),
                                                                      s.extras["lacam_status"]), params_axis=0))
    extra = {"lacam_iterations": iterations, "restart_after": restart_after, "bound": bound}
    t0 = time.perf_counter()
    if one_shot:
        solve = jax.jit(jax.vmap(lacam.solve, in_axes=(0, 0, 0, None)), static_argnums=3)
        compiled = solve.lower(params, start.env.positions, start.env.goals, cfg).compile()
        rollout = rollout.lower(None, params, None, start, run_key).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = jax.block_until_ready(compiled(params, start.env.positions, start.env.goals))
        plan_s = time.perf_counter() - t0
        start = start.replace(policy=policy.with_plans(start.policy, result, start.env.time))
        t0 = time.perf_counter()
        final, (blocked, _) = jax.block_until_ready(rollout(None, params, None, start, run_key))
        run_s = plan_s + time.perf_counter() - t0
        status = np.asarray(result.status)
        extra.update(plan_s=plan_s, planner_solved=float((status == lacam.SOLVED).mean()),
                     planner_status={name: int((status == k).sum()) for k, name in enumerate(lacam.STATUS_NAMES)},
                     iterations_max=int(np.asarray(result.iterations).max()),
                     nodes_mean=float(np.asarray(result.nodes).mean()))
        seconds = plan_s
    else:
        rollout = rollout.lower(None, params, None, start, run_key).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        final, (blocked, status) = jax.block_until_ready(rollout(None, params, None, start, run_key))
        run_s = seconds = time.perf_counter() - t0
        status = np.asarray(status)
        extra.update(replan_every=replan_every, planner_solved=float((status == lacam.SOLVED).mean()))
    return final.env, int(np.asarray(blocked).sum()), compile_s, run_s, seconds, extra


TASKS = ("mapf", "lmapf")


def planner_names(tasks=TASKS) -> tuple[str, ...]:
    """The registered planners (:func:`experts.registry.names`) that support some of ``tasks``."""
    from experts.registry import names

    return tuple(dict.fromkeys(name for task in tasks for name in names(task)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    p.add_argument("--maps", type=int, default=128, help="how many of the 128 maze maps (the first ones)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    p.add_argument("--root", default=str(MAZES), help="directory of the POGEMA mazes files")
    p.add_argument("--planner", nargs="+", default=["pibt"], choices=planner_names(),
                   help="planners to run, each on every (task, N), from experts/registry.py: pibt (the one-step "
                        "expert), lacam (its batched search timed alone), ... (each must support every --tasks)")
    p.add_argument("--lacam-iterations", type=int, default=2000,
                   help="LaCAM's iteration (and node) budget per instance (default 2000)")
    p.add_argument("--replan-every", type=int, default=16, help="lifelong LaCAM: steps between replans (default 16)")
    p.add_argument("--lacam-restart-after", type=int, default=10,
                   help="LaCAM restarts from the start after this many stalled expansions (0: never; default 10)")
    p.add_argument("--lacam-depth-horizon", action="store_true",
                   help="LaCAM prunes by depth only, not by depth + the makespan lower bound (the former rule)")
    args = p.parse_args(argv)
    for name, value, low in (("--lacam-iterations", args.lacam_iterations, 1), ("--replan-every", args.replan_every, 1),
                             ("--maps", args.maps, 1)):
        if value < low or (name == "--lacam-iterations" and value >= 2**24):
            print(f"pogema_suite: error: {name} must be a positive integer below 2^24, got {value}", file=sys.stderr)
            return 2
    if args.lacam_restart_after < 0:
        print(f"pogema_suite: error: --lacam-restart-after must be >= 0, got {args.lacam_restart_after}",
              file=sys.stderr)
        return 2
    if min(args.agents) < 1:
        print(f"pogema_suite: error: --agents must be positive, got {min(args.agents)}", file=sys.stderr)
        return 2

    from env.errors import InputError
    from experts.registry import check_task

    try:
        for planner in args.planner:
            for task in args.tasks:
                check_task(planner, task)
    except InputError as e:
        print(f"pogema_suite: error: --planner {e}", file=sys.stderr)
        return 2
    root = pathlib.Path(args.root)
    names = [f"validation-mazes-seed-{i:03d}" for i in range(min(args.maps, 128))]
    result = {"machine": machine(), "rows": []}
    try:
        for task in args.tasks:
            for n in args.agents:
                for planner in args.planner:
                    result["rows"].append(run_setting(task, n, names, root, planner=planner,
                                                      lacam_iterations=args.lacam_iterations,
                                                      replan_every=args.replan_every,
                                                      lacam_restart_after=args.lacam_restart_after,
                                                      lacam_bound=not args.lacam_depth_horizon))
                    print(f"pogema_suite: done {task} N={n} {planner}", file=sys.stderr, flush=True)
    except InputError as e:
        print(f"pogema_suite: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"machine: {describe(result['machine'])}")
    print(f"POGEMA mazes, {len(names)} maps, scenario seed 0, 128 steps, collision pogema_soft, "
          f"planners {', '.join(args.planner)}")
    rows = result["rows"]
    one_shot = [r for r in rows if r["task"] == "mapf"]
    if one_shot:
        print(f"{'one-shot N':>10} {'planner':>7} {'success':>8} {'ISR':>6} {'SoC':>8} {'SoC(succ)':>10} "
              f"{'makespan(succ)':>15} {'coll':>5} {'s/instance':>11}")
        for r in one_shot:
            fmt = lambda x: f"{x:.1f}" if x is not None else "-"
            print(f"{r['agents']:>10} {r['planner']:>7} {r['success']:>8.3f} {r['isr']:>6.3f} {r['soc']:>8.1f} "
                  f"{fmt(r['soc_success']):>10} {fmt(r['makespan_success']):>15} {r['collisions']:>5} "
                  f"{r['seconds_per_instance']:>11.4f}")
    lifelong = [r for r in rows if r["task"] == "lmapf"]
    if lifelong:
        print(f"{'lifelong N':>10} {'planner':>7} {'throughput':>11} {'coll':>5} {'s/instance':>11}")
        for r in lifelong:
            print(f"{r['agents']:>10} {r['planner']:>7} {r['throughput']:>11.3f} {r['collisions']:>5} "
                  f"{r['seconds_per_instance']:>11.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
