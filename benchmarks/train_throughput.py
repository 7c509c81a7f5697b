"""Training speed and memory: agent-steps per second of whole training iterations, where the time
goes, peak memory, and the FLOP/s they reach.

For each model preset (default ``tiny``) and each agent count (default 8, 64 and 256) this builds
the training program of the demo config (``separ train``'s default: MAPD on warehouse_small,
8 envs x 32 steps, the default PPO epochs and minibatches; ``--set key=value`` changes any key)
with ``env.num_agents = N`` and times:

* whole iterations: the jitted chunk the CLI runs, one iteration per call (rollout with
  observations, PIBT labels and autoregressive decoding (``model.decoding``: Jacobi passes by
  default, ``--set model.decoding=scan`` for the cached scan), GAE, the PPO + BC updates);
* the two halves on their own (``Trainer.collect``: the rollout; ``Trainer.learn``: GAE and
  the updates), each jitted by itself on the same state;
* inside the update, where one minibatch gradient step spends its time (:func:`update_parts`):
  the gradients of the CNN, the LSTM, the encoder, the two teacher-forced decoder passes and the
  whole loss, each over the first minibatch (``profile.minibatch_step_ms``).

The compile is excluded (reported separately); each timed call ends with ``block_until_ready``
and the state is threaded from call to call as in training. Each (preset, N) row runs in a
fresh subprocess, so ``peak_rss_gb`` (the process's maximum resident set) is that row's alone;
beside it ``estimated_train_memory_gb`` is ``separ model-info``'s estimate
(:func:`separ_jax.model.memory.training_memory`) for the same shapes.

Baseline, measured in the same run: this machine's float32 matrix-multiply rate (the median of
jitted ``n x n @ n x n`` products, ``--matmul-n``). The ratio printed is achieved model FLOP/s /
matmul FLOP/s: how much of the machine's dense-matmul speed an iteration turns into model
arithmetic.

    python benchmarks/train_throughput.py [--presets tiny] [--agents 8 64 256] [--repeats 3]
                                          [--json] [--set key=value ...] [--matmul-n 2048]

``--json`` prints one object: ``machine``, ``matmul`` and ``rows`` (one per preset and N, with
``preset``, ``agents``, ``agent_steps_per_s``, ``rollout_agent_steps_per_s``,
``update_agent_steps_per_s``, ``peak_rss_gb``, ``profile`` ...).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import statistics
import subprocess
import sys
import time

from benchmarks.machine_info import describe, machine

REPO = pathlib.Path(__file__).resolve().parents[1]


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


def _median_time(fn, args, repeats: int) -> float:
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


PARTS = ("cnn", "lstm", "encoder", "decoder", "loss")


def update_parts(trainer, runner, collected, repeats: int) -> dict:
    """Where one PPO + BC minibatch step of the update spends its time, by part.

    Each part's gradient (with respect to all parameters) over the first minibatch of
    ``collected`` is timed as ``epochs x minibatches`` steps of a ``lax.scan`` — the update's own
    shape — that moves the parameters a tiny step along the gradient every time, so XLA cannot
    hoist a loop-invariant gradient out of the loop (a scan over constant parameters measures
    one step, not all of them). Parts: ``cnn`` (the feature extractor's CNN + FC over the
    ``[T, b, N]`` observations), ``lstm`` (the LSTM over time, from fixed CNN outputs),
    ``encoder``, ``decoder`` (the two teacher-forced passes: PPO's actions and BC's labels, with
    the geometry of the config) and ``loss`` (the whole :meth:`Trainer.loss`, all of them
    together). Returns seconds per minibatch step per part.
    """
    import jax
    import jax.numpy as jnp
    from jax import lax

    from separ_jax.model.decoding import decode_teacher_forced
    from separ_jax.model.geometry import Geometry
    from separ_jax.model.network import SeparNetwork

    config, model = trainer.config, trainer.model
    net = model.network
    steps = config.ppo.epochs * config.ppo.minibatches
    size = config.num_envs // config.ppo.minibatches
    params = runner.params
    advantages, returns, _ = jax.jit(trainer.advantages)(runner, collected.traj, collected.last_values)
    first = lambda x, axis: jax.tree.map(lambda a: a[:, :size] if axis == 1 else a[:size], x)
    traj, carry0 = first(collected.traj, 1), first(collected.carry0, 0)
    batch = (traj, carry0, advantages[:, :size], returns[:, :size], None)
    t, b, n = traj.obs.shape[:3]
    obstacles = trainer.env.params.obstacles
    flat = lambda x: x.reshape((t * b, *x.shape[2:]))
    mask = jnp.ones((t * b, n), bool)
    geometry = (Geometry(positions=flat(traj.positions), obstacles=obstacles)
                if model.config.uses_geometry else None)

    def cnn(p):
        return net.apply(p, traj.obs, method=SeparNetwork.embed)

    def lstm(p, u):
        body = lambda c, xs: net.apply(p, c, xs[0], xs[1], method=SeparNetwork.recur)
        return lax.scan(body, carry0, (u, traj.reset))[1]

    u = jax.jit(cnn)(params)
    z = jax.jit(lstm)(params, u)
    rep = jax.jit(lambda p: net.apply(p, flat(z), mask, method=SeparNetwork.encode)[0])(params)

    def decoder(p):
        total = 0.0
        for actions in (traj.actions, traj.expert_actions):
            out = decode_teacher_forced(net, p, rep, mask, flat(traj.order), flat(actions), geometry)
            total = total + jnp.sum(out.log_probs) + jnp.sum(out.entropy)
        return total

    scalar = {
        "cnn": lambda p: jnp.sum(cnn(p)),
        "lstm": lambda p: jnp.sum(lstm(p, u)),
        "encoder": lambda p: jnp.sum(net.apply(p, flat(z), mask, method=SeparNetwork.encode)[0]),
        "decoder": decoder,
        "loss": lambda p: trainer.loss(p, batch, 1.0, obstacles)[0],
    }

    def timed(fn):
        def run(p):
            def body(p, _):
                g = jax.grad(fn)(p)
                return jax.tree.map(lambda a, d: a - 1e-12 * d, p, g), None
            return lax.scan(body, p, None, length=steps)[0]
        compiled = jax.jit(run)
        jax.block_until_ready(compiled(params))  # compile, excluded
        return _median_time(compiled, (params,), repeats) / steps

    return {name: timed(fn) for name, fn in scalar.items()}


def train_speed(preset: str, agents: int, overrides: list[str], repeats: int) -> dict:
    """Times whole training iterations, their halves and the update's CNN (see the module doc)
    for model ``preset`` with ``agents`` agents; returns one row."""
    import jax
    import jax.numpy as jnp

    from separ_jax.config import resolve_config
    from separ_jax.model.flops import training_flops_per_agent_step
    from separ_jax.model.memory import training_memory
    from separ_jax.model.network import SeparNetwork
    from separ_jax.train import Trainer

    config = resolve_config("demo", None, [f"model={preset}", f"env.num_agents={agents}", *overrides])
    trainer = Trainer(config)
    runner = trainer.init(jax.random.PRNGKey(config.seed))
    t0 = time.perf_counter()
    runner, _ = jax.block_until_ready(trainer.run_chunk(runner, 1))
    compile_s = time.perf_counter() - t0
    iteration_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        runner, _ = jax.block_until_ready(trainer.run_chunk(runner, 1))
        iteration_s.append(time.perf_counter() - t0)
    assert not bool(runner.nonfinite), "training state went non-finite during the benchmark"

    env_params, tables = trainer.env.params, trainer.tables
    collect = jax.jit(trainer.collect)
    learn = jax.jit(trainer.learn)
    collected = jax.block_until_ready(collect(runner, env_params, tables))
    jax.block_until_ready(learn(runner, collected, env_params.obstacles))
    collect_s = _median_time(collect, (runner, env_params, tables), repeats)
    learn_s = _median_time(learn, (runner, collected, env_params.obstacles), repeats)

    parts = update_parts(trainer, runner, collected, repeats)
    cnn_s = parts["cnn"] * config.ppo.epochs * config.ppo.minibatches

    n, b, t = agents, config.num_envs, config.rollout_steps
    agent_steps = n * b * t
    seconds = statistics.median(iteration_s)
    cfg = config.model.model_config(config.env.fov)
    flops = training_flops_per_agent_step(cfg, n, t, config.ppo.epochs,
                                          expert_stream=config.loss.bc_source in ("expert", "both"))
    estimate = training_memory(cfg, agents=n, num_envs=b, rollout_steps=t,
                               minibatches=config.ppo.minibatches)
    peak_rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9
    return {
        "preset": preset, "map": config.env.map, "agents": n, "num_envs": b, "rollout_steps": t,
        "epochs": config.ppo.epochs, "minibatches": config.ppo.minibatches,
        "compile_and_first_s": round(compile_s, 1), "iteration_s": seconds, "iteration_s_min": min(iteration_s),
        "rollout_s": collect_s, "update_s": learn_s,
        "agent_steps_per_s": agent_steps / seconds,
        "rollout_agent_steps_per_s": agent_steps / collect_s,
        "update_agent_steps_per_s": agent_steps / learn_s,
        "profile": {
            "rollout_fraction": collect_s / (collect_s + learn_s),
            "update_fraction": learn_s / (collect_s + learn_s),
            "update_cnn_forward_backward_s": cnn_s,
            "update_cnn_fraction_of_update": cnn_s / learn_s,
            "minibatch_step_ms": {k: 1e3 * v for k, v in parts.items()},
        },
        "peak_rss_gb": peak_rss_gb,
        "estimated_train_memory_gb": estimate["train_memory_gb"],
        "flops_per_agent_step": {"rollout": flops.rollout, "update": flops.update,
                                 "expert_rollout": flops.expert_rollout, "total": flops.total},
        "model_flops_per_s": flops.total * agent_steps / seconds,
        "repeats": repeats,
    }


def _row_in_subprocess(preset: str, agents: int, overrides: list[str], repeats: int, log) -> dict:
    cmd = [sys.executable, __file__, "--row", preset, str(agents), "--repeats", str(repeats)]
    for o in overrides:
        cmd += ["--set", o]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"row {preset} N={agents} failed (exit {proc.returncode}): {tail[0]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    log(f"  {preset} N={agents}: {row['agent_steps_per_s']:,.0f} agent-steps/s "
        f"({row['iteration_s']:.2f} s/iteration; rollout {row['rollout_s']:.2f} s, update {row['update_s']:.2f} s), "
        f"peak RSS {row['peak_rss_gb']:.2f} GB, compile {row['compile_and_first_s']:.0f} s "
        f"[{time.perf_counter() - t0:.0f} s]")
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="tiny")
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 64, 256], metavar="N")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--matmul-n", type=int, default=2048)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a key of the demo config (as separ train --set)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--row", nargs=2, metavar=("PRESET", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.repeats < 1 or args.matmul_n < 1 or any(n < 1 for n in args.agents):
        print("train_throughput: error: --repeats, --matmul-n and --agents must be positive", file=sys.stderr)
        return 2
    from env.errors import InputError

    if args.row:  # one row, in this (fresh) process: its peak RSS is the row's own
        try:
            row = train_speed(args.row[0], int(args.row[1]), args.set, args.repeats)
        except InputError as e:
            print(f"train_throughput: error: {e}", file=sys.stderr)
            return 2
        print(json.dumps(row))
        return 0

    log = (lambda *a, **k: print(*a, **k, file=sys.stderr)) if args.json else print
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    try:
        from separ_jax.config import resolve_config

        for p in presets:  # bad presets or keys: one line before any subprocess starts
            resolve_config("demo", None, [f"model={p}", *args.set])
        rows = [_row_in_subprocess(p, n, args.set, args.repeats, log) for p in presets for n in args.agents]
    except InputError as e:
        print(f"train_throughput: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        print(f"train_throughput: error: {e}", file=sys.stderr)
        return 1
    mm = matmul_flops(args.matmul_n, args.repeats)
    for r in rows:
        r["fraction_of_matmul"] = r["model_flops_per_s"] / mm["flops_per_s"]
    report = {"machine": machine(), "matmul": mm, "rows": rows}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"machine: {describe(report['machine'])}")
    print(f"matmul baseline: float32 {mm['n']}^3 in {1e3 * mm['seconds']:.1f} ms = {mm['flops_per_s'] / 1e9:.1f} GFLOP/s")
    print("| preset | N | B x T | s / iteration | agent-steps/s | rollout agent-steps/s | update agent-steps/s | "
          "update CNN share | peak RSS GB (estimate) | model GFLOP/s | of matmul |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['agents']} | {r['num_envs']} x {r['rollout_steps']} | {r['iteration_s']:.2f} | "
              f"{r['agent_steps_per_s']:,.0f} | {r['rollout_agent_steps_per_s']:,.0f} | {r['update_agent_steps_per_s']:,.0f} | "
              f"{100 * r['profile']['update_cnn_fraction_of_update']:.0f}% | {r['peak_rss_gb']:.2f} "
              f"({r['estimated_train_memory_gb']:.2f}) | {r['model_flops_per_s'] / 1e9:.2f} | "
              f"{100 * r['fraction_of_matmul']:.1f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
