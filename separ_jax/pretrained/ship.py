"""Ships a trained run as a pretrained policy: the policy file, its model card, its results.

    python -m separ_jax.pretrained.ship NAME RUN_DIR [RUN_DIR ...] \\
        --eval MAP:AGENTS:STEPS:EPISODES[:TASK] [--eval ...] [--commands CMD ...] [--out DIR]

``RUN_DIR``s are the stages of a curriculum in order (each later one trained with
``init_from`` = the one before; one directory for a single run); the last one's network is
shipped. Each ``--eval`` is one evaluation of the shipped policy against PIBT on the same
instances (:func:`separ_jax.evaluate.compare_with_expert`, seed 0); the first should be
small: ``tests/test_pretrained.py`` reproduces it. ``--commands`` gives each stage's training
command as it was run (recorded verbatim in the card). ``--after NAME`` continues a shipped
policy's curriculum: the first run directory started from ``pretrained:NAME`` (its
``init_from``), whose card's stages come first in the new card (their run directories need not
exist any more). Writes ``NAME.msgpack``, ``NAME.json``
and ``NAME.md`` into ``--out`` (default: this package directory), each atomically.

The card's training facts come from the run directories themselves: the config
(``config.toml`` via the checkpoint's metadata), iterations and agent-steps, and the wall time
of the training chunks (from ``metrics.jsonl``: the sum of each chunk's agent-steps over its
measured rate, so it excludes compiles and the final evaluation).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

from env.errors import InputError
from separ_jax.pretrained.registry import DIRECTORY


def parse_eval(text: str) -> dict:
    """``MAP:AGENTS:STEPS:EPISODES[:TASK]`` -> the evaluation's settings (InputError if malformed)."""
    parts = text.rsplit(":", 4)
    task = None
    if len(parts) == 5 and not parts[4].isdigit():
        task = parts.pop()
    else:
        parts = text.rsplit(":", 3)
    if len(parts) != 4 or not parts[0] or not all(p.isdigit() and int(p) > 0 for p in parts[1:]):
        raise InputError(f"--eval {text!r}: expected MAP:AGENTS:STEPS:EPISODES[:TASK] with positive integers")
    return {"map": parts[0], "agents": int(parts[1]), "steps": int(parts[2]), "episodes": int(parts[3]), "task": task}


def stage_facts(run_dir: str) -> dict:
    """Training facts of one run directory: config, iterations, agent-steps, training wall seconds."""
    from separ_jax.config import flatten
    from separ_jax.policy_io import load_policy
    from separ_jax.progress import read_metrics

    config, _ = load_policy(run_dir)
    rows = read_metrics(os.path.join(run_dir, "metrics.jsonl"))
    per_it = config.num_envs * config.rollout_steps * config.env.num_agents
    wall = sum(per_it / r["agent_steps_per_s"] for r in rows if r.get("agent_steps_per_s"))
    last = rows[-1] if rows else {}
    return {"run_dir": os.path.abspath(run_dir), "config": flatten(config), "iterations": len(rows),
            "agent_steps": per_it * len(rows), "wall_s": round(wall, 1),
            "final_train_throughput": last.get("throughput"), "final_expert_agreement": last.get("expert_agreement")}


def evaluate(policy_file: str, setting: dict) -> dict:
    """One ``--eval`` of the policy in ``policy_file``: greedy, sampled and PIBT on the same instances."""
    from env.map_specs import load_map
    from separ_jax.policy_io import load_policy
    from separ_jax.evaluate import Instances, compare_with_expert

    config, params = load_policy(policy_file)
    task = setting["task"] or config.env.task
    t0 = time.perf_counter()
    r = compare_with_expert(config, params, Instances(grid_map=load_map(setting["map"]), agents=setting["agents"],
                                                      steps=setting["steps"], episodes=setting["episodes"], seed=0,
                                                      task=task))
    cmd = (f"separ eval --checkpoint pretrained:NAME --map {setting['map']} --agents {setting['agents']} "
           f"--steps {setting['steps']} --episodes {setting['episodes']} --task {task} --seed 0")
    return {**setting, "task": task, "seed": 0, "command": cmd,
            "greedy_throughput": r["greedy"]["throughput"], "sampled_throughput": r["sampled"]["throughput"],
            "expert_throughput": r["expert"]["throughput"], "greedy_fraction_of_expert": r["fraction_of_expert"],
            "greedy_collisions": r["greedy"]["collisions"], "eval_s": round(time.perf_counter() - t0, 1)}


def machine() -> dict:
    import jax

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "backend": jax.default_backend(), "jax": jax.__version__}


def markdown(card: dict) -> str:
    """The model card as Markdown."""
    lines = [f"# pretrained:{card['name']}", "", card.get("description", ""), "",
             f"Load: `separ eval --checkpoint pretrained:{card['name']}` or "
             f"`separ_jax.pretrained.load({card['name']!r})`.", "", "## Training", ""]
    for i, st in enumerate(card["stages"], 1):
        c = st["config"]
        lines.append(f"{i}. `{st['command']}`: {st['iterations']} iterations, {st['agent_steps']:,} agent-steps, "
                     f"{st['wall_s']:.0f} s of training ({c['env.num_agents']} agents on {c['env.map']}, {c['env.task']})")
    lines += ["", f"Total: {card['agent_steps']:,} agent-steps, {card['wall_s']:.0f} s, seed {card['seed']}, on "
              f"{card['machine']['processor']} x{card['machine']['cpu_count']} ({card['machine']['backend']}, "
              f"jax {card['machine']['jax']}).", "", "## Results (greedy vs PIBT, same instances, seed 0)", "",
              "| map | task | agents | steps | episodes | greedy | sampled | PIBT | greedy / PIBT |", "|---|---|---|---|---|---|---|---|---|"]
    for r in card["results"]:
        lines.append(f"| {r['map']} | {r['task']} | {r['agents']} | {r['steps']} | {r['episodes']} | {r['greedy_throughput']:.4f} | "
                     f"{r['sampled_throughput']:.4f} | {r['expert_throughput']:.4f} | {r['greedy_fraction_of_expert']:.3f} |")
    lines += ["", "Throughput = goals reached per step (MAPD: pickups and deliveries). Each row's command: "
              "`" + card["results"][0]["command"].replace("NAME", card["name"]) + "` (and so on)."]
    return "\n".join(lines) + "\n"


def earlier_stages(after: str, first_run_dir: str) -> list[dict]:
    """The stages of the shipped card ``after`` (a pretrained name), checked to be where
    ``first_run_dir`` started: its ``init_from`` must be ``pretrained:AFTER`` (InputError if not)."""
    from separ_jax.pretrained.registry import card as read_card

    first = stage_facts(first_run_dir)["config"].get("init_from", "")
    if first != f"pretrained:{after}":
        raise InputError(f"--after {after}: {first_run_dir} started from {first or 'a fresh initialisation'!r}, "
                         f"not pretrained:{after}")
    return list(read_card(after)["stages"])


def ship(name: str, run_dirs: list[str], evals: list[dict], commands: list[str] | None = None,
         out_dir: str = DIRECTORY, description: str = "", after: str = "") -> dict:
    """Writes ``NAME.msgpack`` (the last stage's policy), ``NAME.json`` and ``NAME.md`` into
    ``out_dir``; returns the card. ``after``: a shipped policy whose card's stages come first
    (:func:`earlier_stages`)."""
    from separ_jax.checkpoint import atomic_write_text
    from separ_jax.policy_io import save_policy

    commands = commands or [f"separ train --out {d}" for d in run_dirs]
    if len(commands) != len(run_dirs):
        raise InputError(f"--commands: {len(commands)} given for {len(run_dirs)} run directories")
    before = earlier_stages(after, run_dirs[0]) if after else []
    stages = before + [{**stage_facts(d), "command": c} for d, c in zip(run_dirs, commands)]
    policy = os.path.join(out_dir, f"{name}.msgpack")
    save_policy(policy, run_dirs[-1], {"pretrained": name})
    card = {"name": name, "description": description, "command": " && ".join(commands),
            "config": stages[-1]["config"], "seed": stages[-1]["config"]["seed"], "stages": stages,
            "agent_steps": sum(s["agent_steps"] for s in stages), "wall_s": round(sum(s["wall_s"] for s in stages), 1),
            "machine": machine(), "shipped": time.strftime("%Y-%m-%d"),
            "results": [evaluate(policy, e) for e in evals]}
    atomic_write_text(os.path.join(out_dir, f"{name}.json"), json.dumps(card, indent=1, sort_keys=True) + "\n")
    atomic_write_text(os.path.join(out_dir, f"{name}.md"), markdown(card))
    return card


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m separ_jax.pretrained.ship", description=__doc__.split("\n\n")[0])
    p.add_argument("name")
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--eval", action="append", default=[], required=True, metavar="MAP:AGENTS:STEPS:EPISODES[:TASK]")
    p.add_argument("--commands", nargs="+", help="each stage's training command, in order")
    p.add_argument("--description", default="")
    p.add_argument("--after", default="", metavar="NAME",
                   help="the first run started from pretrained:NAME: that card's stages come first")
    p.add_argument("--out", default=DIRECTORY)
    args = p.parse_args(argv)
    try:
        card = ship(args.name, args.run_dirs, [parse_eval(e) for e in args.eval], args.commands, args.out,
                    args.description, args.after)
    except InputError as e:
        print(f"ship: error: {e}", file=sys.stderr)
        return 2
    print(markdown(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
