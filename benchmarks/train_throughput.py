"""Training speed: agent-steps per second of whole training iterations, and the FLOP/s they reach.

For each model preset (default ``tiny`` and ``paper``) this builds the training program of the
demo config (``separ train``'s default: MAPD, 8 agents on a warehouse, 8 envs x 32 steps, 4
epochs x 2 minibatches; ``--set key=value`` changes any key) and times whole iterations:
rollout with observations, PIBT labels and cached autoregressive decoding, GAE, and the PPO + BC
updates — the jitted chunk the CLI runs, with one iteration per call. The compile is excluded;
each timed call is ended by ``block_until_ready`` and the state is threaded from call to call as
in training. Reported per preset: seconds per iteration (median), agent-steps/s (= T·B·N /
seconds), the rollout alone (the same jitted rollout, timed separately), model FLOPs per
agent-step of an iteration (analytic, :func:`separ_jax.model.flops.training_flops_per_agent_step`:
executed matmul FLOPs, backward = 2x forward) and the achieved FLOP/s.

Baseline, measured in the same run: this machine's float32 matrix-multiply rate, the median
of ``--repeats`` jitted ``n x n @ n x n`` products (``--matmul-n``, default 2048). The ratio
printed is achieved model FLOP/s / matmul FLOP/s — how much of the machine's dense-matmul speed a
training iteration turns into model arithmetic.

    python benchmarks/train_throughput.py [--presets tiny,paper] [--repeats 5] [--json]
                                          [--set key=value ...] [--matmul-n 2048]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

from machine_info import describe, machine

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def matmul_flops(n: int, repeats: int) -> dict:
    """Median float32 ``n x n @ n x n`` FLOP/s (2 n^3 per product)."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    f = jax.jit(jnp.matmul)
    jax.block_until_ready(f(a, b))
    times = []
    for _ in range(max(repeats, 3)):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a, b))
        times.append(time.perf_counter() - t0)
    seconds = statistics.median(times)
    return {"n": n, "seconds": seconds, "flops_per_s": 2.0 * n ** 3 / seconds}


def train_speed(preset: str, overrides: list[str], repeats: int, log=print) -> dict:
    """Times whole training iterations of the demo config with model ``preset``."""
    import jax

    from separ_jax.config import resolve_config
    from separ_jax.model import make_config
    from separ_jax.model.flops import training_flops_per_agent_step
    from separ_jax.train import Trainer

    config = resolve_config("demo", None, [f"model={preset}", *overrides])
    trainer = Trainer(config)
    runner = trainer.init(jax.random.PRNGKey(config.seed))
    t0 = time.perf_counter()
    runner, _ = jax.block_until_ready(trainer.run_chunk(runner, 1))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        runner, metrics = jax.block_until_ready(trainer.run_chunk(runner, 1))
        times.append(time.perf_counter() - t0)
    assert not bool(runner.nonfinite), "training state went non-finite during the benchmark"

    rollout = jax.jit(lambda r: trainer.rollout(r.params, trainer.env.params, trainer.tables, r.policy, r.key))
    jax.block_until_ready(rollout(runner))
    roll_times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(rollout(runner))
        roll_times.append(time.perf_counter() - t0)

    n, b, t = config.env.num_agents, config.num_envs, config.rollout_steps
    agent_steps = n * b * t
    seconds = statistics.median(times)
    flops = training_flops_per_agent_step(make_config(preset, fov=config.env.fov), n, t, config.ppo.epochs,
                                          expert_stream=config.loss.bc_source in ("expert", "both"))
    out = {
        "preset": preset, "map": config.env.map, "agents": n, "num_envs": b, "rollout_steps": t,
        "epochs": config.ppo.epochs, "minibatches": config.ppo.minibatches,
        "compile_and_first_s": round(compile_s, 1), "iteration_s": seconds, "iteration_s_min": min(times),
        "rollout_s": statistics.median(roll_times), "agent_steps_per_s": agent_steps / seconds,
        "rollout_agent_steps_per_s": agent_steps / statistics.median(roll_times),
        "flops_per_agent_step": {"rollout": flops.rollout, "update": flops.update,
                                 "expert_rollout": flops.expert_rollout, "total": flops.total},
        "model_flops_per_s": flops.total * agent_steps / seconds,
        "repeats": repeats,
    }
    log(f"  {preset}: compile {compile_s:.0f}s, {seconds:.2f} s/iteration ({agent_steps} agent-steps), "
        f"rollout {out['rollout_s']:.2f} s")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="tiny,paper")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--matmul-n", type=int, default=2048)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the demo config (as separ train --set)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.matmul_n < 1:
        print("train_throughput: error: --repeats and --matmul-n must be positive", file=sys.stderr)
        return 2
    from env.errors import InputError

    log = (lambda *a, **k: print(*a, **k, file=sys.stderr)) if args.json else print
    try:
        runs = [train_speed(p.strip(), args.set, args.repeats, log) for p in args.presets.split(",") if p.strip()]
    except InputError as e:
        print(f"train_throughput: error: {e}", file=sys.stderr)
        return 2
    mm = matmul_flops(args.matmul_n, args.repeats)
    for r in runs:
        r["fraction_of_matmul"] = r["model_flops_per_s"] / mm["flops_per_s"]
    report = {"machine": machine(), "matmul": mm, "runs": runs}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    m = report["machine"]
    print(f"machine: {describe(m)}")
    print(f"matmul baseline: float32 {mm['n']}^3 in {1e3 * mm['seconds']:.1f} ms = {mm['flops_per_s'] / 1e9:.1f} GFLOP/s")
    print("| preset | map | N | B x T | s / iteration | agent-steps/s | rollout agent-steps/s | "
          "MFLOP / agent-step (rollout + update) | model GFLOP/s | of matmul |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in runs:
        f = r["flops_per_agent_step"]
        print(f"| {r['preset']} | {r['map']} | {r['agents']} | {r['num_envs']} x {r['rollout_steps']} | "
              f"{r['iteration_s']:.2f} | {r['agent_steps_per_s']:,.0f} | {r['rollout_agent_steps_per_s']:,.0f} | "
              f"{f['total'] / 1e6:.1f} ({f['rollout'] / 1e6:.2f} + {f['update'] / 1e6:.1f}) | "
              f"{r['model_flops_per_s'] / 1e9:.2f} | {100 * r['fraction_of_matmul']:.1f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
