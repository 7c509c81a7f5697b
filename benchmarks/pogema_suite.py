"""PIBT on the POGEMA mazes benchmark: one-shot success and sum of costs, lifelong throughput.

Setting (from the shared POGEMA evaluation data, ``../shared/maps/mazes``): the 128
``validation-mazes-seed-XXX`` maps, the scenario of seed 0 of each (explicit starts and goals
from ``02-mazes-{mapf,lmapf}-scenarios.yaml``, the first N agents), the environment settings of
``02-mazes-{mapf,lmapf}-eval-config.yaml`` through :func:`env.scenarios.pogema_env_config`
(128 steps, ``on_target: nothing`` -> ``mapf``, ``restart`` -> ``lmapf`` with the scenario's goal
sequences, ``collision_system: soft`` -> ``pogema_soft``), N = 8, 16, 32, 64 agents.

All maps of one (task, N) run as one vmapped, jitted rollout (maps padded with obstacles to a
common size, see :mod:`experts.batching`; this does not change any move).

Metrics per (task, N), means over maps:
  * one-shot: ``success`` (CSR: every agent on its goal at the end), ``isr`` (fraction of agents
    on their goal at the end), ``soc`` (sum over agents of the step at which each reached its
    goal and stayed, 128 for one that is not on it at the end), also over successful episodes
    only, and ``makespan`` (over successful episodes);
  * lifelong: ``throughput`` (goals reached per step, POGEMA's avg_throughput);
  * ``collisions``: blocked moves summed over all maps (PIBT plans conflict-free: 0).

    python benchmarks/pogema_suite.py [--json] [--agents 8 16 32 64] [--maps 128] [--tasks mapf lmapf]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from machine_info import describe, machine

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MAZES = REPO.parent / "shared" / "maps" / "mazes"


def run_setting(task: str, n: int, map_names: list[str], root: pathlib.Path, seed: int = 0) -> dict:
    """One (task, N) over the maps: a vmapped PIBT rollout and its metrics."""
    import jax

    from env.environment import Environment
    from env.scenarios import pogema_env_config, pogema_instance
    from experts.batching import pad_map, stack_params
    from experts.rollout import baseline_rollout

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
    run = baseline_rollout(envs[0], steps, policy="pibt", params_batched=True)
    keys = jax.random.split(jax.random.key(seed), len(envs))  # only the expert's tie-breaks use it
    t0 = time.perf_counter()
    jax.block_until_ready(run(params, keys))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(params, keys))
    run_s = time.perf_counter() - t0
    metrics = jax.device_get(jax.vmap(envs[0].metrics)(out.final, params))

    row = {"task": task, "agents": n, "maps": len(envs), "steps": steps, "collisions": int(out.blocked.sum()),
           "build_s": build_s, "compile_s": compile_s, "run_s": run_s,
           "ms_per_env_step": 1000.0 * run_s / (steps * len(envs))}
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    p.add_argument("--maps", type=int, default=128, help="how many of the 128 maze maps (the first ones)")
    p.add_argument("--tasks", nargs="+", default=["mapf", "lmapf"], choices=["mapf", "lmapf"])
    p.add_argument("--root", default=str(MAZES), help="directory of the POGEMA mazes files")
    args = p.parse_args(argv)

    from env.errors import InputError

    root = pathlib.Path(args.root)
    names = [f"validation-mazes-seed-{i:03d}" for i in range(min(args.maps, 128))]
    result = {"machine": machine(), "rows": []}
    try:
        for task in args.tasks:
            for n in args.agents:
                result["rows"].append(run_setting(task, n, names, root))
                print(f"pogema_suite: done {task} N={n}", file=sys.stderr, flush=True)
    except InputError as e:
        print(f"pogema_suite: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"machine: {describe(result['machine'])}")
    print(f"POGEMA mazes, {len(names)} maps, scenario seed 0, 128 steps, collision pogema_soft, policy PIBT")
    rows = result["rows"]
    one_shot = [r for r in rows if r["task"] == "mapf"]
    if one_shot:
        print(f"{'one-shot N':>10} {'success':>8} {'ISR':>6} {'SoC':>8} {'SoC(succ)':>10} {'makespan(succ)':>15} {'coll':>5} {'ms/env-step':>12}")
        for r in one_shot:
            fmt = lambda x: f"{x:.1f}" if x is not None else "-"
            print(f"{r['agents']:>10} {r['success']:>8.3f} {r['isr']:>6.3f} {r['soc']:>8.1f} {fmt(r['soc_success']):>10} "
                  f"{fmt(r['makespan_success']):>15} {r['collisions']:>5} {r['ms_per_env_step']:>12.4f}")
    lifelong = [r for r in rows if r["task"] == "lmapf"]
    if lifelong:
        print(f"{'lifelong N':>10} {'throughput':>11} {'coll':>5} {'ms/env-step':>12}")
        for r in lifelong:
            print(f"{r['agents']:>10} {r['throughput']:>11.3f} {r['collisions']:>5} {r['ms_per_env_step']:>12.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
