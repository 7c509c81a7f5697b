"""Out-of-distribution maps: a policy trained on ``warehouse_large`` on ``warehouse_huge``,
``warehouse_huge2`` and ``warehouse_huge3``, normalised by PIBT (the paper's Fig. "ood", which
normalises by LaCAM2; LaCAM here plans MAPF only, so the MAPD yardsticks are PIBT and PIBT with swap).

For each map and N, SePar (greedy, as trained), PIBT and PIBT with swap (:mod:`experts.pibt_swap`,
which does not gridlock at the stations as plain PIBT does) play the same ``episodes`` MAPD
instances (the keys of ``seed``); ``separ_over_pibt`` = SePar's throughput / PIBT's and
``separ_over_pibt_swap`` the same against PIBT with swap (goals reached per step, pickups and
drop-offs, the environment's own metric).
"""

from __future__ import annotations

import argparse
from typing import Callable, Optional

from .common import (TrainedPolicy, add_episode_arguments, episode_settings, evaluate_on, load_trained, mapd_env,
                     md_table, planner_runner, ratio, separ_runner)
from . import plotting

NAME = "ood"
MAPS = ("warehouse_huge", "warehouse_huge2", "warehouse_huge3")
DEFAULT_CHECKPOINT = "pretrained:warehouse_large"
FULL = {"maps": list(MAPS), "agents": [32, 64, 128, 256, 512], "steps": 2000, "episodes": 5}
QUICK = {"maps": ["warehouse_huge", "warehouse_huge3"], "agents": [32], "steps": 64, "episodes": 1}
BASELINES = ("pibt", "pibt_swap")
"""The planners of :mod:`experts.registry` SePar is normalised by (``separ_over_NAME``)."""
PAPER = ("SePar paper: trained on warehouse_small / warehouse_large, normalised by LaCAM2 on the huge maps; "
         "well above SCRIMP, a notable gap to LaCAM2, weakest on warehouse_huge3 (a different layout)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment's own flags."""
    add_episode_arguments(p, FULL, QUICK)
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, metavar="SPEC",
                   help=f"the trained policy (default {DEFAULT_CHECKPOINT})")


def settings(args: argparse.Namespace) -> dict:
    """The run's settings from the flags (``--quick`` defaults where a flag is absent), checked."""
    return {**episode_settings(args, FULL, QUICK), "checkpoint": args.checkpoint}

def execute(args: argparse.Namespace, log: Callable = lambda *_: None) -> dict:
    """Loads the checkpoint, then :func:`run`."""
    s = settings(args)
    return run(load_trained(s["checkpoint"]), s["maps"], s["agents"], s["steps"], s["episodes"], s["seed"], log)


def run(policy: TrainedPolicy, maps: list[str], agents: list[int], steps: int, episodes: int, seed: int = 0,
        log: Callable = lambda *_: None) -> dict:
    """The experiment (see the module docstring).

    Returns the JSON object: ``settings``, ``policy`` (:meth:`TrainedPolicy.describe`), ``rows``
    (one per map x N x policy in ``separ_greedy``, ``pibt``, ``pibt_swap``: ``throughput`` [goals/step],
    ``throughput_std``, ``deliveries_per_step``, ``collisions``, ``blocked_per_agent_step``,
    ``episodes``, ``wall_s``), ``normalised`` (one per map x N: ``separ_over_pibt``,
    ``separ_over_pibt_swap``), ``anchors``, ``paper``.
    """
    import jax

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    rows, normalised, grids = [], [], {}
    for map_name in maps:
        for n in agents:
            log(f"  {map_name} N={n}")
            env = mapd_env(policy, map_name, n, steps, grids)
            runs = {"separ_greedy": separ_runner(policy, env, True), **{b: planner_runner(b, env) for b in BASELINES}}
            results = evaluate_on(env, runs, keys, log)
            for name, m in results.items():
                rows.append({"map": map_name, "agents": n, "policy": name, "throughput": m["throughput"],
                             "throughput_std": m["throughput_std"], "deliveries_per_step": m["deliveries_per_step"],
                             "collisions": m["collisions"], "blocked_per_agent_step": m["blocked_per_agent_step"],
                             "episodes": m["episodes"], "wall_s": m["wall_s"]})
            separ_tp = results["separ_greedy"]["throughput"]
            normalised.append({"map": map_name, "agents": n,
                               **{f"separ_over_{b}": ratio(separ_tp, results[b]["throughput"]) for b in BASELINES}})
    return {
        "experiment": NAME,
        "settings": {"maps": maps, "agents": agents, "steps": steps, "episodes": episodes, "seed": seed, "task": "mapd",
                     "metric": "separ_over_pibt (separ_over_pibt_swap): SePar's greedy throughput / PIBT's "
                               "(PIBT with swap's) on the same instances (goals reached per step, pickups and "
                               "drop-offs)"},
        "policy": policy.describe(),
        "rows": rows,
        "normalised": normalised,
        "anchors": {"available": False, "reason": "../shared/anchors has no rows for the warehouse_huge maps"},
        "paper": PAPER,
    }


def markdown(result: dict) -> str:
    """The result as Markdown: SePar / PIBT per map (rows) and N (columns), then the throughputs."""
    s, p = result["settings"], result["policy"]
    norm = {(r["map"], r["agents"]): r["separ_over_pibt"] for r in result["normalised"]}
    norm_swap = {(r["map"], r["agents"]): r.get("separ_over_pibt_swap") for r in result["normalised"]}
    tp = {(r["map"], r["agents"], r["policy"]): r["throughput"] for r in result["rows"]}
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}%"
    swap_tp = lambda m, n: "" if (m, n, "pibt_swap") not in tp else f" / {tp[(m, n, 'pibt_swap')]:.3f}"
    out = [f"# Out-of-distribution maps: SePar / PIBT ({s['steps']} steps, {s['episodes']} instance(s), "
           f"seed {s['seed']})", "",
           f"Policy: `{p['spec']}` (trained on {p['trained_map']}, {p['trained_agents']} agents, {p['trained_task']}).",
           "", md_table(["map"] + [f"N={n}" for n in s["agents"]],
                        [[m] + [pct(norm.get((m, n))) for n in s["agents"]] for m in s["maps"]]), "",
           "SePar / PIBT with swap:", "",
           md_table(["map"] + [f"N={n}" for n in s["agents"]],
                    [[m] + [pct(norm_swap.get((m, n))) for n in s["agents"]] for m in s["maps"]]), "",
           "Goals per step (SePar greedy / PIBT / PIBT with swap):", "",
           md_table(["map"] + [f"N={n}" for n in s["agents"]],
                    [[m] + [f"{tp[(m, n, 'separ_greedy')]:.3f} / {tp[(m, n, 'pibt')]:.3f}{swap_tp(m, n)}"
                            for n in s["agents"]] for m in s["maps"]]),
           "", f"Published baselines: {result['anchors']['reason']}.", "", result["paper"], ""]
    return "\n".join(out)


def plot(result: dict, path: str) -> Optional[str]:
    """Grouped bars of SePar / PIBT with swap (percent; SePar / PIBT for results without it) per
    map, one bar per N."""
    s = result["settings"]
    swap = all(r.get("separ_over_pibt_swap") is not None for r in result["normalised"])
    key, label = ("separ_over_pibt_swap", "PIBT with swap's") if swap else ("separ_over_pibt", "PIBT's")
    norm = {(r["map"], r["agents"]): r.get(key) for r in result["normalised"]}
    bars = {f"N={n}": [None if norm.get((m, n)) is None else 100 * norm[(m, n)] for m in s["maps"]]
            for n in s["agents"]}
    return plotting.bar_plot(path, s["maps"], bars, f"SePar (trained on {result['policy']['trained_map']}) on unseen "
                                                    f"maps, {s['steps']}-step MAPD", f"% of {label} throughput",
                             hline=100.0)
