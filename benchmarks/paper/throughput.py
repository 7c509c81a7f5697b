"""MAPD throughput against the number of agents on ``warehouse_small`` and ``warehouse_large``
(the paper's Fig. "mapd_results" a, b).

For each map and each N, on the same ``episodes`` instances (the keys of ``seed``,
:func:`env.rollout.reset_episodes`), one episode of ``steps`` steps of:

* ``separ_greedy``: the map's trained policy (``--checkpoint``), greedy, decoding in its
  training order, as trained (with or without the decoding shield, ``model.shield``);
* ``separ_sampled``: the same network sampling its actions;
* ``separ_greedy_no_shield`` (the checkpoint has the shield) or ``separ_greedy_shield`` (it has
  not): greedy with the shield switched the other way (a decoding mask only, no parameters);
* ``pibt``: the jittable PIBT expert;
* ``pibt_swap``: PIBT with lacam3's swap operation (:mod:`experts.pibt_swap`). Plain PIBT
  gridlocks in long MAPD episodes on these maps (the border stations are dead ends an agent can
  leave only through the next agent's cell), so PIBT's throughput over 2,000 steps is mostly
  that of its first few hundred; PIBT with swap keeps delivering and is the stronger yardstick;
* ablations (greedy, as trained): ``rl_only``, ``bc_only``, ``follower`` (SePar-Follower) and
  any other name given by ``--policy NAME=SPEC`` (every map) or ``--policy NAME=MAP=SPEC`` (one
  map). Without a flag, ablation NAME on map MAP is the shipped ``pretrained:MAP_NAME`` where
  there is one (:mod:`separ_jax.pretrained`: trained like the map's SePar policy, minus the
  ingredient the ablation removes); a known ablation with no checkpoint on any map is reported
  as ``{"available": false, "reason": ...}``, and a map without one gets no row for it.

The metric is the environment's own ``throughput``: goals reached per step, pickups and drop-offs
both counting (as ``separ eval`` and :func:`separ_jax.evaluate.compare_with_expert` report it);
``deliveries_per_step`` beside it. Each row's ``ratio_to_pibt`` = its throughput / PIBT's on the
same map, N and instances, ``ratio_to_pibt_swap`` the same against PIBT with swap. Episodes:
2,000 steps by default (``--steps 20000`` as the paper).
"""

from __future__ import annotations

import argparse
from typing import Callable, Optional

from env.errors import InputError

from .common import (TrainedPolicy, add_episode_arguments, checkpoint_specs, episode_settings, evaluate_on,
                     load_trained, mapd_env, md_table, named_specs, planner_runner, ratio, separ_runner,
                     split_assignment)
from . import plotting

NAME = "throughput"
MAPS = ("warehouse_small", "warehouse_large")
DEFAULT_CHECKPOINTS = {"warehouse_small": "pretrained:warehouse_small", "warehouse_large": "pretrained:warehouse_large"}
FULL = {"maps": list(MAPS), "agents": [32, 64, 128, 256, 512], "steps": 2000, "episodes": 5}
QUICK = {"maps": ["warehouse_small"], "agents": [32], "steps": 64, "episodes": 1}
BASELINES = {"pibt": "the PIBT expert", "pibt_swap": "PIBT with swap (experts/pibt_swap.py)"}
"""The planners of :mod:`experts.registry` run beside SePar (name -> what it is); every row has
``ratio_to_NAME`` = its throughput / that planner's on the same instances."""

ABLATIONS = {
    "rl_only": "no checkpoint given: train one with `separ train --preset rl_only --set env.map=MAP` and pass "
               "--policy rl_only=DIR",
    "bc_only": "no checkpoint given: train one with `separ train --preset bc_only --set env.map=MAP` and pass "
               "--policy bc_only=DIR",
    "follower": "no checkpoint given: SePar-Follower (SePar's network on Follower's observation: obstacles, other "
                "agents and the own shortest path, model.observation = follower; trained by RL alone): train one with "
                "`separ train --preset follower --set env.map=MAP` and pass --policy follower=DIR",
}
PAPER = ("SePar paper: above 128 agents SePar keeps 50-90% of LaCAM2's throughput; SCRIMP and PRIMAL2 reach "
         "7-15% of SePar's (no per-N numbers are published in ../shared/anchors for these maps)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment's own flags (the common ones are the CLI's)."""
    add_episode_arguments(p, FULL, QUICK, steps_note="; the paper: 20000")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[MAP=]SPEC",
                   help="the trained policy: a run directory, a checkpoint or policy file, or pretrained:NAME; "
                        "MAP=SPEC for one map (default: pretrained:MAP for the two paper maps, "
                        "pretrained:warehouse_large for any other)")
    p.add_argument("--policy", action="append", default=[], metavar="NAME=[MAP=]SPEC",
                   help="an ablation checkpoint, evaluated greedy on every map (or on MAP): rl_only, bc_only, "
                        "follower (SePar-Follower) or any other name (repeatable; default: the shipped "
                        "pretrained:MAP_NAME of each known ablation, where there is one)")
    p.add_argument("--no-sampled", action="store_true", help="skip the sampled policy")
    p.add_argument("--no-shield-variant", action="store_true",
                   help="skip greedy with the shield switched the other way (without it a policy trained with the "
                        "shield collides almost every move: benchmarks/RESULTS.md)")


def settings(args: argparse.Namespace) -> dict:
    """The run's settings from the flags (``--quick`` defaults where a flag is absent), checked."""
    s = {**episode_settings(args, FULL, QUICK), "sampled": not args.no_sampled,
         "other_shield": not args.no_shield_variant}
    defaults = {m: DEFAULT_CHECKPOINTS.get(m, "pretrained:warehouse_large") for m in s["maps"]}
    s["checkpoints"] = checkpoint_specs(args.checkpoint, s["maps"], defaults)
    s["ablations"] = ablation_specs(args.policy, s["maps"])
    return s


def ablation_specs(values: list[str], maps: list[str]) -> dict[str, dict[str, str]]:
    """``{name: {map: spec}}`` of the ablations: the shipped ``pretrained:MAP_NAME`` of each
    known ablation (where shipped), then the ``--policy NAME=[MAP=]SPEC`` values over them."""
    from separ_jax.pretrained.registry import available

    shipped = set(available())
    specs = {name: {m: f"pretrained:{m}_{name}" for m in maps if f"{m}_{name}" in shipped} for name in ABLATIONS}
    for name, value in named_specs(values).items():
        target, spec = split_assignment(value, maps)
        if not spec:
            raise InputError(f"--policy {name}={value}: empty checkpoint spec")
        specs.setdefault(name, {}).update({t: spec for t in ([target] if target else maps)})
    return {name: per_map for name, per_map in specs.items() if per_map}


def execute(args: argparse.Namespace, log: Callable = lambda *_: None) -> dict:
    """Loads the checkpoints named by the flags, then :func:`run`."""
    s = settings(args)
    cache: dict = {}
    policies = {m: load_trained(spec, "--checkpoint", cache) for m, spec in s["checkpoints"].items()}
    ablations = {name: {m: load_trained(spec, f"--policy {name}", cache) for m, spec in per_map.items()}
                 for name, per_map in s["ablations"].items()}
    return run(policies, s["maps"], s["agents"], s["steps"], s["episodes"], s["seed"], ablations,
               sampled=s["sampled"], other_shield=s["other_shield"], log=log)


def shield_variant(policy: TrainedPolicy) -> tuple[str, TrainedPolicy]:
    """``(name, policy)`` of greedy with the shield the other way round from the checkpoint."""
    if policy.config.model.shield:
        return "separ_greedy_no_shield", policy.with_shield(False)
    return "separ_greedy_shield", policy.with_shield(True)


def _ablations_per_map(ablations: dict, maps: list[str]) -> dict[str, dict[str, TrainedPolicy]]:
    """``{name: {map: policy}}`` restricted to ``maps``; a bare policy stands for every map."""
    per_map = {name: a if isinstance(a, dict) else dict.fromkeys(maps, a) for name, a in ablations.items()}
    return {name: {m: p for m, p in a.items() if m in maps} for name, a in per_map.items()}


def run(policies: dict[str, TrainedPolicy], maps: list[str], agents: list[int], steps: int, episodes: int,
        seed: int = 0, ablations: Optional[dict[str, TrainedPolicy | dict[str, TrainedPolicy]]] = None,
        sampled: bool = True, other_shield: bool = True, log: Callable = lambda *_: None) -> dict:
    """The experiment (see the module docstring).

    Args:
      policies: the trained policy of each map (``{map: TrainedPolicy}``).
      maps: map specs (:func:`env.map_specs.load_map`); agents: the N; steps: T per episode;
      episodes: B instances per (map, N), the keys ``split(PRNGKey(seed), B)``.
      ablations: ``{name: TrainedPolicy}`` (evaluated greedy on every map) or
        ``{name: {map: TrainedPolicy}}`` (on those maps only).
      sampled: also run the sampled policy.
      other_shield: also run greedy with the shield the other way (:func:`shield_variant`).
    Returns:
      the JSON object: ``settings``, ``policies`` (per map, :meth:`TrainedPolicy.describe`),
      ``variants`` (per map: variant name -> what it is), ``ablations`` (name ->
      ``{"available": true, "maps": {map: description}, ...the first map's description}`` or
      ``{"available": false, "reason"}``), ``rows`` (one per
      map x N x policy: ``map, agents, policy, throughput`` [goals/step], ``throughput_std``,
      ``deliveries_per_step``, ``collisions`` [blocked moves per episode],
      ``blocked_per_agent_step``, ``episodes``, ``wall_s`` [s, compile included],
      ``ratio_to_pibt``), ``anchors`` and ``paper``.
    """
    import jax

    ablations = _ablations_per_map(ablations or {}, maps)
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    rows, variants, grids = [], {}, {}
    for map_name in maps:
        policy = policies[map_name]
        shield_name, shielded = shield_variant(policy)
        variants[map_name] = {
            "separ_greedy": f"greedy, as trained (shield {'on' if policy.config.model.shield else 'off'})",
            **({"separ_sampled": "sampled actions, as trained"} if sampled else {}),
            **({shield_name: f"greedy, shield {'off' if policy.config.model.shield else 'on'}"}
               if other_shield else {}),
            **BASELINES,
            **{name: f"ablation {name}, greedy as trained" for name, a in ablations.items() if map_name in a},
        }
        for n in agents:
            log(f"  {map_name} N={n}")
            env = mapd_env(policy, map_name, n, steps, grids)
            runs = {"separ_greedy": separ_runner(policy, env, True)}
            if sampled:
                runs["separ_sampled"] = separ_runner(policy, env, False)
            if other_shield:
                runs[shield_name] = separ_runner(shielded, env, True)
            for name, per_map in ablations.items():
                if map_name in per_map:  # the same env: the same instances
                    runs[name] = separ_runner(per_map[map_name], env, True)
            runs.update({name: planner_runner(name, env) for name in BASELINES})
            results = evaluate_on(env, runs, keys, log)
            for name, m in results.items():
                rows.append({"map": map_name, "agents": n, "policy": name, "throughput": m["throughput"],
                             "throughput_std": m["throughput_std"], "deliveries_per_step": m["deliveries_per_step"],
                             "collisions": m["collisions"], "blocked_per_agent_step": m["blocked_per_agent_step"],
                             "episodes": m["episodes"], "wall_s": m["wall_s"],
                             **{f"ratio_to_{b}": ratio(m["throughput"], results[b]["throughput"]) for b in BASELINES}})
    ablation_report = {name: {"available": True, **next(iter(per_map.values())).describe(),
                              "maps": {m: p.describe() for m, p in per_map.items()}}
                       for name, per_map in ablations.items() if per_map}
    for name, reason in ABLATIONS.items():
        ablation_report.setdefault(name, {"available": False, "reason": reason})
    return {
        "experiment": NAME,
        "settings": {"maps": maps, "agents": agents, "steps": steps, "episodes": episodes, "seed": seed,
                     "task": "mapd", "metric": "throughput: goals reached per step (pickups and drop-offs), "
                                               "the environment's own; ratio_to_pibt and ratio_to_pibt_swap on the same "
                                               "instances"},
        "policies": {m: policies[m].describe() for m in maps},
        "variants": variants,
        "ablations": ablation_report,
        "rows": rows,
        "anchors": {"available": False, "reason": "../shared/anchors has no per-N rows for warehouse_small / "
                                                  "warehouse_large MAPD (only the paper's summary, see 'paper')"},
        "paper": PAPER,
    }


def _policies_in(rows: list[dict], map_name: str) -> list[str]:
    return list(dict.fromkeys(r["policy"] for r in rows if r["map"] == map_name))


def _percents(name: str, row: dict) -> str:
    """`` (x% / y%)``: the row's throughput against each baseline's, PIBT's and PIBT with swap's
    ("" for the baselines themselves)."""
    if name in BASELINES:
        return ""
    pct = lambda x: "-" if x is None else f"{100 * x:.0f}%"
    return " (" + " / ".join(pct(row.get(f"ratio_to_{b}")) for b in BASELINES) + ")"


def markdown(result: dict) -> str:
    """The result as Markdown: per map, throughput (goals/step) and SePar / PIBT per N."""
    s = result["settings"]
    out = [f"# MAPD throughput vs agents ({s['steps']} steps, {s['episodes']} instance(s) per point, seed {s['seed']})",
           "", f"Metric: {s['metric']}.", ""]
    for map_name in s["maps"]:
        p = result["policies"][map_name]
        out += [f"## {map_name}", "",
                f"Policy: `{p['spec']}` (trained on {p['trained_map']}, {p['trained_agents']} agents, "
                f"{p['trained_task']}; model {p['preset']}, bind {p['bind']}, shield {p['shield']}, "
                f"order {p['order']}).",
                ""]
        names = _policies_in(result["rows"], map_name)
        table = []
        for n in s["agents"]:
            by = {r["policy"]: r for r in result["rows"] if r["map"] == map_name and r["agents"] == n}
            cells = [str(n)]
            for name in names:
                r = by.get(name)
                cells.append("-" if r is None else f"{r['throughput']:.3f}" + _percents(name, r))
            table.append(cells)
        out += [md_table(["N"] + names, table), "",
                "Cells: goals per step (percent of PIBT's / of PIBT with swap's on the same instances).", ""]
    out += ["## Ablations", ""]
    for name, a in result["ablations"].items():
        if not a["available"]:
            out.append(f"- `{name}`: not available: {a['reason']}")
            continue
        out.append(f"- `{name}`: " + "; ".join(
            f"{m}: `{d['spec']}` (trained on {d['trained_map']}, {d['trained_agents']} agents, {d['iterations']} "
            f"iterations in its last stage)" for m, d in a["maps"].items()))
    out += ["", f"Published baselines: {result['anchors']['reason']}.", "", result["paper"], ""]
    return "\n".join(out)


def plot(result: dict, path: str) -> Optional[str]:
    """Throughput vs N per map (top) and each policy / PIBT (bottom). ``None`` when written,
    else why not (:func:`plotting.line_plot`)."""
    s = result["settings"]
    tops, bottoms, swaps = [], [], []
    for map_name in s["maps"]:
        names = _policies_in(result["rows"], map_name)
        rows = [r for r in result["rows"] if r["map"] == map_name]
        series = lambda key, skip=(): [plotting.Series(name, [r["agents"] for r in rows if r["policy"] == name],
                                                       [r[key] for r in rows if r["policy"] == name])
                                       for name in names if name not in skip]
        tops.append(plotting.Panel(f"{map_name}: MAPD throughput", "agents", "goals per step", series("throughput"),
                                   logx=True, xticks=s["agents"], ylim=(0, None)))
        bottoms.append(plotting.Panel(f"{map_name}: fraction of PIBT", "agents", "throughput / PIBT's",
                                      series("ratio_to_pibt", skip=tuple(BASELINES)), logx=True,
                                      xticks=s["agents"], hline=1.0, ylim=(0, None)))
        if any("ratio_to_pibt_swap" in r for r in rows):
            swaps.append(plotting.Panel(f"{map_name}: fraction of PIBT with swap", "agents",
                                        "throughput / PIBT with swap's",
                                        series("ratio_to_pibt_swap", skip=tuple(BASELINES)), logx=True,
                                        xticks=s["agents"], hline=1.0, ylim=(0, None)))
    return plotting.line_plot(path, tops + bottoms + swaps, f"MAPD throughput, {s['steps']}-step episodes "
                                                    f"(no published per-N baselines for these maps)",
                              ncols=len(tops))
