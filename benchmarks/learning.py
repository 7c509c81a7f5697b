"""Learning, measured: the demo's greedy policy against the PIBT expert, for mixed RL + BC,
BC-only and RL-only.

Each variant trains the default demo config (``separ train``'s preset ``demo``; ``--set`` changes
any key for all variants) with the same seed; the variants differ only in the loss weights:

  mixed    the demo as it is (PPO + behaviour cloning on the states the policy visits)
  bc_only  ``loss.rl_weight=0``   (the preset ``bc_only``)
  rl_only  ``loss.bc_weight=0``   (the preset ``rl_only``; the paper's "RL without IL")

Training runs through the same jitted chunk the CLI runs (``Trainer.run_chunk``, ``chunk``
iterations per call). Every ``--eval-every`` iterations (rounded up to whole chunks) the current
parameters act *greedily* for one episode in ``--eval-episodes`` environments; the baseline,
measured in the same run, is the PIBT expert on the very same instances (same starts, same order
streams: ``separ_jax.evaluate``). The figure is greedy MAPD throughput (goals per step, pickups
and drop-offs) / the expert's. The training clock excludes the evaluations; it includes the
compile of the chunk, as a user's run does.

Outputs: a table per variant, the learning curves as a PNG (``--plot``; fraction of the expert
against training seconds, the 60% goal dashed; matplotlib, ``pip install 'separ-jax[plot]'``), and
``--json`` for one JSON object.

    python benchmarks/learning.py [--variants mixed,bc_only,rl_only] [--eval-every 10]
        [--eval-episodes 32] [--set key=value ...] [--plot benchmarks/learning_curve.png] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

from benchmarks.machine_info import describe, machine

REPO = pathlib.Path(__file__).resolve().parents[1]

VARIANTS = {"mixed": "demo", "bc_only": "bc_only", "rl_only": "rl_only"}  # variant -> separ_jax.config preset
COLOURS = {"mixed": (31, 119, 180), "bc_only": (44, 160, 44), "rl_only": (214, 39, 40)}
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]

# Switches a variant name may add to its base with "+" (e.g. ``mixed+bind+shield+per_agent``,
# ``rl_only+shield``): each is a set of config overrides applied after the base preset and
# before ``--set``. ``plain`` spells out the paper's MAT (no binding, no shield, joint advantage).
SWITCHES = {
    "plain": ["model.bind=false", "model.shield=false", "loss.advantage=joint", "ppo.value_norm=false"],
    "bind": ["model.bind=true"], "nobind": ["model.bind=false"],
    "shield": ["model.shield=true"], "noshield": ["model.shield=false"],
    "per_agent": ["loss.advantage=per_agent"], "joint": ["loss.advantage=joint"],
    "value_norm": ["ppo.value_norm=true"], "no_value_norm": ["ppo.value_norm=false"],
    "index": ["loss.order=index"], "priority": ["loss.order=priority"], "commit": ["loss.order=commit"],
    # The update's split (issue 12: fewer gradient steps per iteration, checked for learning).
    "epochs1": ["ppo.epochs=1"], "epochs2": ["ppo.epochs=2"], "mb1": ["ppo.minibatches=1"],
}


def variant_config(name: str, overrides: list[str]):
    """``(config, base preset, switch overrides)`` of a variant name ``base[+switch...]``."""
    from env.errors import InputError
    from separ_jax.config import resolve_config

    base, *switches = name.split("+")
    if base not in VARIANTS:
        raise InputError(f"--variants: unknown base {base!r} in {name!r} (one of {', '.join(VARIANTS)})")
    extra = []
    for switch in switches:
        if switch not in SWITCHES:
            raise InputError(f"--variants: unknown switch {switch!r} in {name!r} (one of {', '.join(SWITCHES)})")
        extra += SWITCHES[switch]
    return resolve_config(VARIANTS[base], None, extra + list(overrides)), VARIANTS[base], extra


def make_evaluator(config, episodes: int, seed: int):
    """``(greedy(params) -> throughput, expert throughput, instances)`` on fixed instances."""
    import dataclasses

    import jax
    import numpy as np

    from env.environment import Environment
    from env.map_specs import load_map
    from env.observation import make_observation_tables
    from env.rollout import make_evaluation
    from experts.registry import make_policy
    from separ_jax.evaluate import separ_policy

    env = Environment(load_map(config.env.map), config.env.env_config())
    tables = make_observation_tables(env)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    greedy = make_evaluation(env, separ_policy(config, env, "greedy"))
    expert = jax.device_get(make_evaluation(env, make_policy("pibt", env))(None, env.params, None, keys)[0])
    expert_tp = float(np.mean(expert["throughput"]))

    def evaluate(params) -> dict:
        m = jax.device_get(greedy(params, env.params, tables, keys)[0])
        return {k: float(np.mean(v)) for k, v in m.items()}

    instances = dataclasses.asdict(env.config) | {"map": config.env.map, "episodes": episodes, "seed": seed}
    return evaluate, expert_tp, instances


def train_variant(name: str, overrides: list[str], eval_every: int, episodes: int, log=print) -> dict:
    import jax

    from separ_jax.train import Trainer

    config, preset, switches = variant_config(name, overrides)
    trainer = Trainer(config)
    evaluate, expert_tp, instances = make_evaluator(config, episodes, seed=config.seed + 1)
    runner = trainer.init(jax.random.PRNGKey(config.seed))

    def point(iteration: int, seconds: float, metrics: dict) -> dict:
        g = evaluate(runner.params)
        row = {"iteration": iteration, "train_seconds": round(seconds, 1), "greedy_throughput": g["throughput"],
               "greedy_collisions": g["collisions"], "greedy_blocked_per_agent_step": g["blocked_per_agent_step"],
               "fraction_of_expert": g["throughput"] / expert_tp}
        row.update({k: metrics[k] for k in ("expert_agreement", "bc_loss", "reward", "throughput") if k in metrics})
        log(f"  {name:8s} it {iteration:4d}  {seconds:6.0f} s  greedy {g['throughput']:.3f} goals/step = "
            f"{100 * row['fraction_of_expert']:5.1f}% of expert  blocked/agent-step {g['blocked_per_agent_step']:.3f}  "
            f"agree {metrics.get('expert_agreement', float('nan')):.2f}", flush=True)
        return row

    curve = [point(0, 0.0, {})]
    done, seconds, next_eval = 0, 0.0, eval_every
    while done < config.iterations:
        length = min(config.chunk, config.iterations - done)
        t0 = time.perf_counter()
        runner, metrics = jax.block_until_ready(trainer.run_chunk(runner, length))
        seconds += time.perf_counter() - t0
        done += length
        if bool(runner.nonfinite):
            log(f"  {name}: non-finite loss at iteration <= {done}; stopped")
            break
        if done >= next_eval or done >= config.iterations:
            last = {k: float(v[-1]) for k, v in jax.device_get(metrics).items()}
            curve.append(point(done, seconds, last))
            next_eval = (done // eval_every + 1) * eval_every
    final = curve[-1]
    return {"variant": name, "preset": preset, "switches": switches, "overrides": overrides, "iterations": done,
            "train_seconds": round(seconds, 1), "expert_throughput": expert_tp,
            "final_fraction_of_expert": final["fraction_of_expert"],
            "best_fraction_of_expert": max(p["fraction_of_expert"] for p in curve),
            "instances": instances, "curve": curve}


def plot(results: list[dict], path: str, goal: float = 0.6) -> None:
    """Fraction of the expert (greedy MAPD throughput / PIBT's on the same instances) against
    training seconds, one line per variant, the goal dashed (matplotlib, the optional extra
    ``separ-jax[plot]``; without it one line on stderr says so and nothing is written).

    ``results``: :func:`train_variant`'s dicts (``variant``, ``curve`` of ``train_seconds`` [s] and
    ``fraction_of_expert``, ``instances``); ``path``: the PNG, written atomically."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        print("learning: the learning-curve PNG needs matplotlib: pip install 'separ-jax[plot]' (not written)",
              file=sys.stderr)
        return
    fig = Figure(figsize=(7.2, 4.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for k, r in enumerate(results):
        colour = tuple(c / 255 for c in COLOURS.get(r["variant"], PALETTE[k % len(PALETTE)]))
        ax.plot([p["train_seconds"] for p in r["curve"]], [100 * p["fraction_of_expert"] for p in r["curve"]],
                marker="o", markersize=3, linewidth=1.8, color=colour, label=r["variant"])
    ax.axhline(100 * goal, color="#787878", linewidth=1, linestyle="--", label=f"goal {100 * goal:.0f}%")
    top = max(100.0, max(100 * p["fraction_of_expert"] for r in results for p in r["curve"]))
    ax.set_ylim(bottom=0, top=1.05 * top)
    ax.set_xlim(left=0)
    ax.set_xlabel("training seconds (compile included, evaluation excluded)", fontsize=9)
    ax.set_ylabel("greedy throughput, % of the PIBT expert's", fontsize=9)
    inst = results[0]["instances"]
    ax.set_title(f"greedy MAPD throughput / PIBT expert's on the same instances: {inst['map']}, "
                 f"{inst['num_agents']} agents, {inst['episodes']} episodes x {inst['max_steps']} steps", fontsize=8)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    fig.tight_layout()
    tmp = f"{path}.tmp{os.getpid()}.png"
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", default="mixed,bc_only,rl_only")
    parser.add_argument("--eval-every", type=int, default=10, help="iterations between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=32)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--plot", default=str(REPO / "benchmarks" / "learning_curve.png"), help="PNG path ('' for none)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v.split("+")[0] not in VARIANTS or any(s not in SWITCHES for s in v.split("+")[1:])]
    if unknown or not names:
        print(f"learning: error: --variants: unknown {unknown} (a base {', '.join(VARIANTS)} with optional "
              f"+switches {', '.join(SWITCHES)})", file=sys.stderr)
        return 2
    if args.eval_every < 1 or args.eval_episodes < 1:
        print("learning: error: --eval-every and --eval-episodes must be positive", file=sys.stderr)
        return 2
    from env.errors import InputError

    log = (lambda *a, **k: print(*a, **k, file=sys.stderr)) if args.json else print
    try:
        results = [train_variant(v, args.set, args.eval_every, args.eval_episodes, log) for v in names]
    except InputError as e:
        print(f"learning: error: {e}", file=sys.stderr)
        return 2
    if args.plot:
        plot(results, args.plot)
    report = {"machine": machine(), "results": results, "plot": args.plot or None}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    m = report["machine"]
    print(f"machine: {describe(m)}")
    print("| variant | iterations | train s | expert goals/step | greedy goals/step | fraction of expert (final) | best | blocked/agent-step |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        f = r["curve"][-1]
        print(f"| {r['variant']} | {r['iterations']} | {r['train_seconds']:.0f} | {r['expert_throughput']:.3f} | "
              f"{f['greedy_throughput']:.3f} | {100 * r['final_fraction_of_expert']:.0f}% | "
              f"{100 * r['best_fraction_of_expert']:.0f}% | {f['greedy_blocked_per_agent_step']:.3f} |")
    if args.plot:
        print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
