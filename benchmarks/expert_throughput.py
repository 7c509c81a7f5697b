"""PIBT expert: MAPD throughput and speed, batched JAX against the recursive numpy reference.

Setting: MAPD on the warehouse presets (default ``warehouse_small`` and ``warehouse_large``),
the seeded order stream with an unlimited backlog (a free agent always takes an order), the
``stay`` collision rule, random starts, for 32..512 agents.

Ours: ``--steps`` steps of ``vmap(env.step ∘ pibt.plan)`` over B environments, run by
:func:`env.rollout.make_evaluation` with the registry's ``pibt`` (one jitted ``lax.scan`` per chunk
of at most 1,024 steps); the compile is excluded, the figure is the fastest of ``--repeats`` timed
calls (the machine is shared: the minimum is the least disturbed). "ours step" = rollout time /
(steps × B): planning plus the env step. "ours plan" = the planner alone: one jitted
``vmap(pibt.plan)`` call over the B envs for each of 16 states sampled evenly from the same
rollout, total time / (16 × B).

Reference: :mod:`experts.reference.pibt` (plain recursive Python/numpy PIBT, the one the tests pin
the JAX planner to) driving a single environment of the same episode as ours' env 0, for
``--ref-steps`` steps; the env step is the same jitted JAX step. Reported: its planning time
per step alone ("ref plan") and per step with the env step and host transfers ("ref loop").
Since both planners choose identical actions, the reference's goals and deliveries equal ours'
env 0 (checked, ``same``).

Ratios per env-step: ``plan x`` = ref plan / ours plan (planner against planner), ``loop x`` =
ref loop / ours step (an expert-driven rollout against an expert-driven rollout).

    python benchmarks/expert_throughput.py [--json] [--maps warehouse_small warehouse_large]
        [--agents 32 64 128 256 512] [--batch 64] [--steps 128] [--ref-steps 128] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from benchmarks.machine_info import describe, machine

import numpy as np


def ours(env, batch: int, steps: int, repeats: int, seed: int, samples: int = 16) -> dict:
    import jax

    from env.rollout import make_evaluation
    from experts import pibt
    from experts.registry import make_policy

    every = max(1, steps // samples)
    if steps % every:
        raise ValueError(f"sample_every={every} must divide steps={steps}")
    # Every step's state and expert state are kept; the planner is timed on every k-th below.
    run_episode = make_evaluation(env, make_policy("pibt", env), steps, emit=lambda s: (s.state, s.policy_state))
    run = lambda params, keys: run_episode(None, params, None, keys)
    keys = jax.random.split(jax.random.key(seed), batch)
    t0 = time.perf_counter()
    metrics, _, (states, experts) = jax.block_until_ready(run(env.params, keys))
    compile_s = time.perf_counter() - t0
    t = _best(lambda: run(env.params, keys), repeats)

    # The planner alone, on states sampled from the rollout: one jitted vmap(plan) call over the
    # B envs per sampled step (call overhead included), summed over the samples.
    plan_batch = jax.jit(jax.vmap(pibt.plan, in_axes=(None, 0, 0)))
    n_samples = steps // every
    sampled = [(jax.tree.map(lambda x: x[s * every], states), jax.tree.map(lambda x: x[s * every], experts))
               for s in range(n_samples)]
    jax.block_until_ready(plan_batch(env.params, *sampled[0]))

    def plan_all():
        for states, experts in sampled:
            actions, _ = jax.block_until_ready(plan_batch(env.params, states, experts))
        return actions

    t_plan = _best(plan_all, repeats)
    metrics = jax.device_get(metrics)  # [B] per name: the episode's goals, deliveries, blocked moves
    goals, deliveries = np.asarray(metrics["goals_reached"]), np.asarray(metrics["deliveries"])
    return {
        "batch": batch, "steps": steps, "compile_s": compile_s, "seconds": t,
        "ms_per_env_step": 1000.0 * t / (steps * batch),
        "ms_per_batch_step": 1000.0 * t / steps,
        "plan_ms_per_env_step": 1000.0 * t_plan / (n_samples * batch),
        "goals_per_step": float(goals.mean() / steps),
        "deliveries_per_step": float(deliveries.mean() / steps),
        "collisions": int(np.asarray(metrics["collisions"]).sum()),
        "env0_goals": int(goals[0]), "env0_deliveries": int(deliveries[0]),
    }


def _best(fn, repeats: int) -> float:
    """Fastest wall-clock seconds of ``repeats`` calls (each waited for)."""
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def reference(env, steps: int, seed: int, batch: int) -> dict:
    """The numpy reference driving env 0 of :func:`ours` (same keys, so the same episode)."""
    import jax
    import jax.numpy as jnp

    from experts import pibt
    from experts.reference.pibt import ReferencePIBT

    key = jax.random.split(jax.random.key(seed), batch)[0]  # env 0's key in ours
    k_env, k_exp, k_run = jax.random.split(key, 3)
    state, expert = env.reset(k_env), pibt.init(k_exp, env.num_agents)
    ref = ReferencePIBT.from_params(env.params)
    step = jax.jit(env.step)
    expert_np = jax.device_get(expert)
    # The env-step keys of ours' env 0 (env.rollout: the run key of instance 0 drives the batch;
    # each step key splits into four, the third split over the environments), prepared before
    # timing so that the loop holds only the plan, the step and transfers.
    env_keys = [jax.random.split(jax.random.split(k, 4)[2], batch)[0] for k in jax.random.split(k_run, steps)]
    # Warm up every op of the loop body (the step's compile, the transfers).
    warm = state
    for k in env_keys[:2]:
        warm, _, _, _ = step(k, warm, jnp.asarray(ref.plan(jax.device_get(warm), expert_np)))
    jax.block_until_ready(warm)
    plan_s = 0.0
    t_loop = time.perf_counter()
    for k in env_keys:
        host = jax.device_get(state)
        t0 = time.perf_counter()
        actions = ref.plan(host, expert_np)
        plan_s += time.perf_counter() - t0
        state, _, _, _ = step(k, state, jnp.asarray(actions))
    jax.block_until_ready(state)
    loop_s = time.perf_counter() - t_loop
    return {
        "steps": steps, "plan_ms_per_step": 1000.0 * plan_s / steps, "loop_ms_per_step": 1000.0 * loop_s / steps,
        "goals": int(np.asarray(state.goals_reached).sum()), "deliveries": int(np.asarray(state.deliveries).sum()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--maps", nargs="+", default=["warehouse_small", "warehouse_large"])
    p.add_argument("--agents", type=int, nargs="+", default=[32, 64, 128, 256, 512])
    p.add_argument("--batch", type=int, default=64,
                   help="B environments for ours (default 64: per env-step cost was lowest around 32-64 on this 2-core machine)")
    p.add_argument("--steps", type=int, default=128, help="steps per timed rollout (ours)")
    p.add_argument("--ref-steps", type=int, default=128, help="steps of the reference (0 skips it)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    from env.environment import Environment
    from env.errors import InputError
    from env.map_specs import load_map
    from env.types import EnvConfig

    result = {"machine": machine(), "setting": "mapd, seeded unlimited order stream, collision stay", "rows": []}
    for map_name in args.maps:
        try:
            grid_map = load_map(map_name)
        except InputError as e:
            print(f"expert_throughput: error: {e}", file=sys.stderr)
            return 2
        for n in args.agents:
            env = Environment(grid_map, EnvConfig(num_agents=n, max_steps=10**9, task="mapd"))
            o = ours(env, args.batch, args.steps, args.repeats, args.seed)
            row = {"map": map_name, "size": f"{grid_map.height}x{grid_map.width}", "free": grid_map.num_free,
                   "agents": n, "ours": o}
            if args.ref_steps:
                r = reference(env, min(args.ref_steps, args.steps), args.seed, args.batch)
                row["reference"] = r
                row["ratio_plan"] = r["plan_ms_per_step"] / o["plan_ms_per_env_step"]
                row["ratio_loop"] = r["loop_ms_per_step"] / o["ms_per_env_step"]
                row["same"] = r["steps"] != args.steps or (r["goals"], r["deliveries"]) == (o["env0_goals"], o["env0_deliveries"])
            result["rows"].append(row)
            print(f"expert_throughput: done {map_name} N={n}", file=sys.stderr, flush=True)
    result["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.json:
        print(json.dumps(result))
        return 0
    m = result["machine"]
    print(f"machine: {describe(m)} -> {m['load_average_end']}")
    print(f"setting: {result['setting']}; ours B={args.batch} envs x {args.steps} steps, best of {args.repeats}")
    print(_HEADER)
    for row in result["rows"]:
        print(_format_row(row))
    return 0


_HEADER = (f"{'map':<16} {'N':>4} {'goals/step':>10} {'deliv/step':>10} {'coll':>4} {'ours plan ms':>12} "
           f"{'ours step ms':>12} {'ref plan ms':>11} {'ref loop ms':>11} {'plan x':>7} {'loop x':>7} {'same':>5}")


def _format_row(row: dict) -> str:
    o, r = row["ours"], row.get("reference")
    ref = (f"{r['plan_ms_per_step']:>11.3f} {r['loop_ms_per_step']:>11.3f} {row['ratio_plan']:>6.1f}x "
           f"{row['ratio_loop']:>6.1f}x {str(row['same']):>5}") if r else ""
    return (f"{row['map']:<16} {row['agents']:>4} {o['goals_per_step']:>10.3f} {o['deliveries_per_step']:>10.3f} "
            f"{o['collisions']:>4} {o['plan_ms_per_env_step']:>12.4f} {o['ms_per_env_step']:>12.4f} {ref}")


if __name__ == "__main__":
    sys.exit(main())
