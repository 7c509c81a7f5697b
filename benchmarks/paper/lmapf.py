"""Lifelong MAPF at high density on the League of Robot Runners small maps (``../shared/maps/lmapf/``):
the planners and the shipped SePar policies beside the published rows (SILLM's appendix Table IV,
``../shared/anchors/lmapf_published.csv``).

For each map and N, on the same ``episodes`` lifelong instances (the keys of ``seed``): PIBT,
PIBT with swap, PIBT on the default crisscross guidance graph (``pibt_guidance_graph``), PIBT on
the map's searched guidance file where ``benchmarks/guidance/MAP.npz`` exists
(``pibt_guidance_graph_searched``) and each SePar policy (``--checkpoint NAME=SPEC``, greedy).
Every row has goals per step over the episode and over each half (a planner that freezes shows
it) and milliseconds per environment step. With the full settings warehouse_small is also swept
over N (planners only).
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import time
from typing import Callable, Optional

from env.errors import InputError

from . import plotting
from .common import SHARED, add_episode_arguments, episode_settings, load_trained, md_table, named_specs

NAME = "lmapf"
MAPS = ("warehouse_small", "sortation_small", "Paris_1_256_small", "random_256_10_small")
MAP_DIR = SHARED / "maps" / "lmapf"
ANCHORS = SHARED / "anchors" / "lmapf_published.csv"
GUIDANCE = pathlib.Path(__file__).resolve().parents[1] / "guidance"
FULL = {"maps": list(MAPS), "agents": [600], "steps": 500, "episodes": 8}
QUICK = {"maps": ["warehouse_small"], "agents": [100], "steps": 50, "episodes": 1}
SWEEP = {"map": "warehouse_small", "agents": [100, 200, 400, 800]}
"""The agent sweep of the full settings (planners only, beside ``FULL``'s N)."""
PLANNERS = ("pibt", "pibt_swap", "pibt_guidance_graph")
DEFAULT_POLICIES = {"separ_mazes": "pretrained:mazes"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment's own flags."""
    add_episode_arguments(p, FULL, QUICK)
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=SPEC",
                   help="a SePar policy to run, greedy (repeatable; default separ_mazes=pretrained:mazes)")
    p.add_argument("--no-separ", action="store_true", help="planners only")
    p.add_argument("--no-sweep", action="store_true", help="full settings without the agent sweep")


def settings(args: argparse.Namespace) -> dict:
    """The run's settings from the flags, checked (one InputError line)."""
    s = episode_settings(args, FULL, QUICK)
    for m in s["maps"]:
        if m not in MAPS:
            raise InputError(f"--maps {m}: not one of the small lmapf maps ({', '.join(MAPS)})")
    policies = {} if args.no_separ else (named_specs(args.checkpoint, "--checkpoint") or dict(DEFAULT_POLICIES))
    sweep = not (args.quick or args.no_sweep or args.agents or args.maps)
    return {**s, "policies": policies, "sweep": SWEEP["agents"] if sweep else []}


def published(path: pathlib.Path = ANCHORS) -> list[dict]:
    """The published lifelong rows of the small maps: ``map, agents, episode_steps, method, value,
    seconds_per_step, source``; empty when the anchors are not there."""
    if not path.exists():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        name = pathlib.Path(r["map"]).stem
        if r["task"] == "lifelong" and name in MAPS:
            out.append({"map": name, "agents": int(r["agents"]), "episode_steps": int(r["episode_steps"]),
                        "method": r["method"], "value": float(r["value"]), "source": r["source"],
                        "seconds_per_step": float(r["seconds_per_step"]) if r["seconds_per_step"] else None})
    return out


def _runs(env, policies: dict, cache: dict) -> dict[str, Callable]:
    """``{name: fn(keys) -> metrics [B]}`` of every planner and policy on ``env`` (halves marked)."""
    from env.observation import make_observation_tables
    from env.rollout import make_evaluation
    from experts.registry import make_policy
    from separ_jax.evaluate import half_marks, separ_policy

    marks = half_marks(env.config.max_steps)
    planners = {name: make_policy(name, env) for name in PLANNERS}
    searched = GUIDANCE / f"{pathlib.Path(env.grid_map.name).stem}.npz"
    if searched.exists():
        planners["pibt_guidance_graph_searched"] = make_policy("pibt_guidance_graph", env, guidance=str(searched))
    runs = {}
    for name, planner in planners.items():
        run = make_evaluation(env, planner, marks=marks)
        runs[name] = lambda keys, run=run: run(None, env.params, None, keys)[0]
    if policies:
        tables = make_observation_tables(env)
        for name, spec in policies.items():
            policy = load_trained(spec, "--checkpoint", cache)
            run = make_evaluation(env, separ_policy(policy.config, env, "greedy"), marks=marks)
            runs[name] = lambda keys, run=run, p=policy: run(p.params, env.params, tables, keys)[0]
    return runs


def _evaluate(map_name: str, n: int, steps: int, keys, policies: dict, cache: dict, log) -> list[dict]:
    import jax
    import numpy as np

    from env.environment import Environment
    from env.map_specs import load_map
    from env.types import EnvConfig
    from separ_jax.evaluate import split_halves

    env = Environment(load_map(str(MAP_DIR / f"{map_name}.map")), EnvConfig(num_agents=n, max_steps=steps, task="lmapf"))
    rows = []
    for name, run in _runs(env, policies, cache).items():
        jax.block_until_ready(run(keys))  # compile
        t0 = time.perf_counter()
        metrics = split_halves(jax.device_get(run(keys)), steps)
        seconds = time.perf_counter() - t0
        mean = lambda k: float(np.mean(np.asarray(metrics[k], np.float64)))
        rows.append({"map": map_name, "agents": n, "policy": name, "throughput": mean("throughput"),
                     "throughput_first_half": mean("throughput_first_half"),
                     "throughput_second_half": mean("throughput_second_half"), "collisions": mean("collisions"),
                     "ms_per_step": 1000.0 * seconds / steps, "episodes": int(keys.shape[0])})
        log(f"    {map_name} N={n} {name:30s} {rows[-1]['throughput']:.3f} goals/step")
    return rows


def execute(args: argparse.Namespace, log: Callable = lambda *_: None) -> dict:
    """The experiment (see the module docstring). ``rows``: one per map x N x policy
    (``throughput``, ``throughput_first_half``, ``throughput_second_half`` [goals/step],
    ``collisions``, ``ms_per_step`` [ms per step of the B episodes]); ``published``: the anchors."""
    import jax

    if not MAP_DIR.is_dir():
        raise InputError(f"the League of Robot Runners maps are not at {MAP_DIR} (they live in ../shared)")
    s = settings(args)
    keys = jax.random.split(jax.random.PRNGKey(s["seed"]), s["episodes"])
    cache, rows = {}, []
    for map_name in s["maps"]:
        for n in s["agents"]:
            rows += _evaluate(map_name, n, s["steps"], keys, s["policies"], cache, log)
    for n in s["sweep"]:
        rows += _evaluate(SWEEP["map"], n, s["steps"], keys, {}, cache, log)
    return {"experiment": NAME, "settings": {**s, "task": "lmapf"}, "rows": rows, "published": published(),
            "note": "planners and policies on the same instances; published rows from their papers (their machines)"}


def _label(row: dict) -> str:
    return f"{row['method']} ({row['source'].split(' (')[0].split(' appendix')[0]})"


def markdown(result: dict) -> str:
    """Goals per step per map at each N (ours, then the published rows at the same N and steps)."""
    s = result["settings"]
    rows, pub = result["rows"], result["published"]
    names = list(dict.fromkeys(r["policy"] for r in rows))
    cell = lambda r: f"{r['throughput']:.3f} ({r['throughput_first_half']:.2f} / {r['throughput_second_half']:.2f})"
    out = [f"# Lifelong MAPF, League of Robot Runners small maps ({s['steps']} steps, {s['episodes']} instance(s), "
           f"seed {s['seed']})", "", "Goals per step (first half / second half):", ""]
    points = list(dict.fromkeys((r["map"], r["agents"]) for r in rows))
    table = []
    for m, n in points:
        here = {r["policy"]: r for r in rows if (r["map"], r["agents"]) == (m, n)}
        table.append([m, str(n)] + [cell(here[k]) if k in here else "-" for k in names])
    out += [md_table(["map", "N"] + names, table), ""]
    same = [p for p in pub if (p["map"], p["agents"]) in points and p["episode_steps"] == s["steps"]]
    if same:
        out += ["Published at the same N and episode length:", "",
                md_table(["map", "N", "method (source)", "goals/step"],
                         [[p["map"], str(p["agents"]), _label(p), p["value"]] for p in same]), ""]
    else:
        out += ["Published rows: none at these settings (full settings: 600 agents, 500 steps).", ""]
    return "\n".join(out)


def plot(result: dict, path: str) -> Optional[str]:
    """Grouped bars per map at the largest common N: ours and the published rows there."""
    s = result["settings"]
    n = max(s["agents"])
    maps = s["maps"]
    rows = {(r["map"], r["policy"]): r["throughput"] for r in result["rows"] if r["agents"] == n}
    names = list(dict.fromkeys(r["policy"] for r in result["rows"] if r["agents"] == n))
    bars = {name: [rows.get((m, name)) for m in maps] for name in names}
    for p in result["published"]:
        if p["agents"] == n and p["episode_steps"] == s["steps"] and p["map"] in maps:
            bars.setdefault(_label(p), [None] * len(maps))[maps.index(p["map"])] = p["value"]
    return plotting.bar_plot(path, maps, bars, f"Lifelong MAPF, {n} agents, {s['steps']} steps", "goals per step")
