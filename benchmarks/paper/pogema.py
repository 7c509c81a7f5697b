"""POGEMA benchmark: mazes one-shot (success rate, SoC) and lifelong (throughput) at 8-64 agents,
POGEMA's warehouse lifelong (throughput) at 32-192 (the paper's Fig. "mapf_results" and the
appendix's full POGEMA results), with the published results of ``../shared/anchors`` beside ours.

Instances are the benchmark's own (``../shared/maps/{mazes,warehouse}``, :mod:`env.scenarios`):
explicit starts and goals (lifelong: each agent's goal sequence) of scenario seed 0 of every
``validation-mazes-seed-XXX`` map, and of seeds 0..127 of ``wfi_warehouse``; the environment
settings of the ``*-eval-config.yaml`` (128 steps; warehouse lifelong 256; collision rule
``pogema_soft``). All instances of one (set, N) run as one vmapped rollout (maps padded with
obstacles to a common size: no move changes, :mod:`env.padding`).

Policies per (set, N):

* ``pibt`` (and ``lacam`` one-shot with ``--lacam``) on the mazes: :func:`pogema_suite.run_setting`,
  the suite's own function, so the numbers are the suite's;
* ``pibt`` on the warehouse and ``separ_greedy`` everywhere: :func:`evaluate_batch` on the same
  instances (the same keys, hence the same PIBT tie-breaks; ``tests/test_paper.py`` checks that it
  gives the suite's PIBT numbers exactly).

Metrics (means over instances, as the suite's): one-shot ``success`` (every agent on its goal at
the end: POGEMA's CSR), ``isr``, ``soc`` (128 for an agent not on its goal at the end),
``soc_success``, ``makespan_success``; lifelong ``throughput`` (goals reached per step: POGEMA's
avg_throughput); ``collisions`` (blocked moves summed over instances). Timings: the suite's rows
keep theirs (``compile_s``, ``run_s``, ``seconds_per_instance``); :func:`evaluate_batch`'s rows have
``wall_s``, compile included. ``ratio_to_pibt``: success
(one-shot) or throughput (lifelong) / PIBT's; ``soc_ratio_to_pibt`` one-shot.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import time
from typing import Callable, Optional

import numpy as np

from .common import (AGENTS_RANGE, SHARED, TrainedPolicy, anchor_series, check_counts, checkpoint_specs, load_trained,
                     md_table, pick, ratio, read_anchors)
from . import plotting
from env.errors import InputError

NAME = "pogema"
DEFAULT_CHECKPOINT = "pretrained:mazes"
BASELINE = "pibt"
"""The planner of :mod:`experts.registry` every row is compared with (``ratio_to_pibt``)."""


@dataclasses.dataclass(frozen=True)
class BenchmarkSet:
    """One POGEMA setting: its files, task, instances and the anchors that match it."""

    name: str  # mazes-one-shot | mazes-lifelong | warehouse-lifelong
    family: str  # mazes | warehouse: the maps directory and the --checkpoint target
    prefix: str  # the files' prefix: 02-mazes-mapf -> 02-mazes-mapf-{eval-config,scenarios}.yaml
    task: str  # mapf (one-shot) | lmapf (lifelong)
    agents: tuple[int, ...]  # the benchmark's agent counts
    quick_agents: tuple[int, ...]
    anchor_task: str  # one-shot | lifelong (the anchors' names)
    anchor_metric: str  # success_rate | avg_throughput

    def instances(self, count: int) -> list[tuple[str, int]]:
        """The first ``count`` (of 128) ``(map name, scenario seed)`` of the set."""
        count = min(count, 128)
        if self.family == "mazes":
            return [(f"validation-mazes-seed-{i:03d}", 0) for i in range(count)]
        return [("wfi_warehouse", s) for s in range(count)]


SETS = {
    "mazes-one-shot": BenchmarkSet("mazes-one-shot", "mazes", "02-mazes-mapf", "mapf", (8, 16, 24, 32, 48, 64),
                                   (8,), "one-shot", "success_rate"),
    "mazes-lifelong": BenchmarkSet("mazes-lifelong", "mazes", "02-mazes-lmapf", "lmapf", (8, 16, 24, 32, 48, 64),
                                   (8,), "lifelong", "avg_throughput"),
    "warehouse-lifelong": BenchmarkSet("warehouse-lifelong", "warehouse", "03-warehouse-lmapf", "lmapf",
                                       (32, 64, 96, 128, 160, 192), (32,), "lifelong", "avg_throughput"),
}
FULL_MAPS, QUICK_MAPS = 128, 4
PAPER = ("SePar paper (trained on mazes): one-shot, SePar's success rate is well above the other learnable "
         "methods; lifelong, slightly below Follower and above every other method except RHCR and Follower")


@dataclasses.dataclass(frozen=True, eq=False)
class PogemaBatch:
    """The instances of one (set, N) ready for one vmapped rollout.

    Attributes:
      env: an :class:`env.environment.Environment` of the batch (static config; any of the maps).
      params: the instances' :class:`env.types.EnvParams` stacked, leading axis ``[B]``.
      tables: their observation tables stacked (``[B, ...]``, corridor counts padded to the largest).
      names: ``[B]`` ``"map:seed"`` of each instance; steps: T; agents: N; task: mapf | lmapf.
    """

    env: object
    params: object
    tables: object
    names: list[str]
    steps: int
    agents: int
    task: str


def load_batch(root, bset: BenchmarkSet, agents: int, instances: list[tuple[str, int]]) -> PogemaBatch:
    """The benchmark's instances of ``bset`` with the first ``agents`` agents, padded and stacked.

    ``root``: the set's directory (``../shared/maps/mazes`` or ``.../warehouse``).
    Raises InputError (a missing file, a scenario with fewer agents, ...).
    """
    import jax
    import jax.numpy as jnp

    from env.environment import Environment
    from env.observation import make_observation_tables
    from env.scenarios import pogema_env_config, pogema_instance
    from env.padding import pad_map
    from experts.batching import stack_params

    root = pathlib.Path(root)
    config = pogema_env_config(str(root / f"{bset.prefix}-eval-config.yaml"), agents)
    loaded = [pogema_instance(str(root / f"{bset.prefix}-scenarios.yaml"), name, seed, agents)
              for name, seed in instances]
    h = max(g.height for g, _ in loaded)
    w = max(g.width for g, _ in loaded)
    envs = [Environment(pad_map(g, h, w), config, instance=inst) for g, inst in loaded]
    counts = [make_observation_tables(e).num_corridors for e in envs]
    tables = [make_observation_tables(e, num_corridors=max(counts)) for e in envs]
    return PogemaBatch(env=envs[0], params=stack_params([e.params for e in envs]),
                       tables=jax.tree.map(lambda *xs: jnp.stack(xs), *tables),
                       names=[f"{n}:{s}" for n, s in instances], steps=config.max_steps, agents=agents,
                       task=config.task)


def batch_metrics(metrics: dict, task: str, agents: int, steps: int) -> dict:
    """The suite's row metrics (:func:`pogema_suite.run_setting`) of per-instance env metrics ``[B]``."""
    out = {"collisions": int(np.asarray(metrics["collisions"]).sum())}
    if task == "mapf":
        success = np.asarray(metrics["success"], bool)
        soc = np.asarray(metrics["soc"], np.float64)
        out.update(success=float(success.mean()), isr=float((np.asarray(metrics["on_goal"]) / agents).mean()),
                   soc=float(soc.mean()), soc_success=float(soc[success].mean()) if success.any() else None,
                   makespan_success=float(np.asarray(metrics["makespan"])[success].mean()) if success.any() else None)
    else:
        out["throughput"] = float((np.asarray(metrics["goals_reached"]) / steps).mean())
    return out


def evaluate_batch(batch: PogemaBatch, policy: Optional[TrainedPolicy], seed: int = 0, planner: str = BASELINE) -> dict:
    """One episode of every instance of ``batch`` under ``policy`` (a trained SePar, greedy), or
    with ``policy=None`` the registry's ``planner`` (default :data:`BASELINE`); the keys are the
    suite's (``split(key(seed), B)``).

    Returns the row: :func:`batch_metrics` plus ``maps`` (B), ``steps`` and ``wall_s`` (seconds of
    the whole evaluation, compile included: the runtime experiment times decisions).
    """
    import jax

    from env.rollout import make_evaluation
    from experts.registry import make_policy
    from separ_jax.evaluate import separ_policy

    if policy is None:
        actor, params, tables = make_policy(planner, batch.env), None, None
    else:
        actor, params, tables = separ_policy(policy.config, batch.env, "greedy"), policy.params, batch.tables
    run = make_evaluation(batch.env, actor, batch.steps, params_axis=0)
    keys = jax.random.split(jax.random.key(seed), len(batch.names))
    t0 = time.perf_counter()
    metrics, _, _ = run(params, batch.params, tables, keys)
    metrics = jax.device_get(metrics)
    return {"maps": len(batch.names), "steps": batch.steps, "wall_s": time.perf_counter() - t0,
            **batch_metrics(metrics, batch.task, batch.agents, batch.steps)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment's own flags."""
    p.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS), metavar="SET",
                   help=f"benchmark settings (default: all: {', '.join(SETS)})")
    p.add_argument("--maps", type=int, metavar="K",
                   help=f"instances per (set, N): the first K of 128 maps (mazes) or seeds (warehouse) "
                        f"(default {FULL_MAPS}; --quick {QUICK_MAPS})")
    p.add_argument("--agents-mazes", type=int, nargs="+", metavar="N",
                   help=f"mazes agent counts (default {list(SETS['mazes-one-shot'].agents)}; "
                        f"--quick {list(SETS['mazes-one-shot'].quick_agents)})")
    p.add_argument("--agents-warehouse", type=int, nargs="+", metavar="N",
                   help=f"warehouse agent counts (default {list(SETS['warehouse-lifelong'].agents)}; "
                        f"--quick {list(SETS['warehouse-lifelong'].quick_agents)})")
    p.add_argument("--lacam", action=argparse.BooleanOptionalAction, default=None,
                   help="also LaCAM on mazes one-shot (pogema_suite's batched search; default: on, off with --quick)")
    p.add_argument("--lacam-iterations", type=int, default=2000, metavar="I",
                   help="LaCAM's iteration and node budget per instance (default 2000)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="[mazes=|warehouse=]SPEC",
                   help=f"the trained policy, for every set or one family (default {DEFAULT_CHECKPOINT} for both)")
    p.add_argument("--root", default=str(SHARED / "maps"), metavar="DIR",
                   help="the POGEMA maps directory holding mazes/ and warehouse/ (default ../shared/maps)")
    p.add_argument("--anchors", default=None, metavar="CSV", help="the published results (default ../shared/anchors/"
                                                                  "pogema_published.csv; a missing default is noted)")


def settings(args: argparse.Namespace) -> dict:
    """The run's settings from the flags (``--quick`` defaults where a flag is absent), checked."""
    quick = args.quick
    sets = list(dict.fromkeys(args.sets))
    agents = {}
    for name in sets:
        bset = SETS[name]
        given = args.agents_mazes if bset.family == "mazes" else args.agents_warehouse
        flag = "--agents-mazes" if bset.family == "mazes" else "--agents-warehouse"
        agents[name] = check_counts(flag, pick(given, list(bset.quick_agents if quick else bset.agents)), *AGENTS_RANGE)
    root = pathlib.Path(args.root)
    for family in {SETS[n].family for n in sets}:
        if not (root / family).is_dir():
            raise InputError(f"--root {args.root}: no {family}/ directory (the POGEMA maps, ../shared/maps)")
    return {"sets": sets, "agents": agents, "root": str(root),
            "maps": check_counts("--maps", pick(args.maps, QUICK_MAPS if quick else FULL_MAPS), 1, 128)[0],
            "lacam": (not quick) if args.lacam is None else args.lacam,
            "lacam_iterations": check_counts("--lacam-iterations", args.lacam_iterations, 1, 2**24 - 1)[0],
            "checkpoints": checkpoint_specs(args.checkpoint, ("mazes", "warehouse"),
                                            {"mazes": DEFAULT_CHECKPOINT, "warehouse": DEFAULT_CHECKPOINT}),
            "anchors": args.anchors, "seed": check_counts("--seed", args.seed, 0, 2**32 - 1)[0]}


def execute(args: argparse.Namespace, log: Callable = lambda *_: None) -> dict:
    """Loads the checkpoints (of the families run), then :func:`run`."""
    s = settings(args)
    cache: dict = {}
    families = {SETS[n].family for n in s["sets"]}
    policies = {f: load_trained(s["checkpoints"][f], "--checkpoint", cache) for f in sorted(families)}
    return run(policies, s["sets"], s["agents"], s["maps"], s["root"], lacam=s["lacam"],
               lacam_iterations=s["lacam_iterations"], anchors_path=s["anchors"], seed=s["seed"], log=log)


def anchors_of(sets: list[str], path=None) -> dict:
    """Per set: ``{"available": True, "metric", "episode_steps", "series": anchor_series}`` of the
    anchors' matching rows, or ``{"available": False, "reason"}`` (the default file missing;
    an explicit ``path`` that cannot be read is an InputError)."""
    out = {}
    for name in sets:
        bset = SETS[name]
        try:
            rows = read_anchors(path, bset.family, bset.anchor_task, bset.anchor_metric)
        except InputError as e:
            if path is not None:
                raise
            out[name] = {"available": False, "reason": str(e)}
            continue
        out[name] = {"available": bool(rows), "metric": bset.anchor_metric,
                     "episode_steps": sorted({r["episode_steps"] for r in rows}), "series": anchor_series(rows)}
        if not rows:
            out[name]["reason"] = f"no rows for {bset.family} {bset.anchor_task} {bset.anchor_metric}"
    return out


def _suite_row(row: dict, set_name: str) -> dict:
    """A :func:`pogema_suite.run_setting` row in this experiment's layout."""
    row = dict(row)
    row["policy"] = row.pop("planner")
    row.pop("failed_maps", None)
    return {"set": set_name, **row}


def run(policies: dict[str, TrainedPolicy], sets: list[str], agents: dict[str, list[int]], maps: int, root,
        lacam: bool = False, lacam_iterations: int = 2000, anchors_path=None, seed: int = 0,
        log: Callable = lambda *_: None) -> dict:
    """The experiment (see the module docstring).

    Args:
      policies: ``{"mazes": TrainedPolicy, "warehouse": TrainedPolicy}`` (the families run).
      sets: names of :data:`SETS`; agents: ``{set: [N]}``; maps: K instances per (set, N);
      root: the directory holding ``mazes/`` and ``warehouse/``; lacam: also LaCAM (mazes one-shot).
    Returns:
      the JSON object: ``settings``, ``policies``, ``rows`` (one per set x N x policy: ``set, task,
      agents, policy, maps, steps`` and the metrics above, ``ratio_to_pibt``, timings), ``anchors``
      (per set, :func:`anchors_of`), ``paper``.
    """
    from benchmarks import pogema_suite as suite

    root = pathlib.Path(root)
    rows = []
    for name in sets:
        bset = SETS[name]
        family_root = root / bset.family
        instances = bset.instances(maps)
        for n in agents[name]:
            log(f"  {name} N={n} ({len(instances)} instances)")
            here = []
            if bset.family == "mazes":
                map_names = [m for m, _ in instances]
                here.append(_suite_row(suite.run_setting(bset.task, n, map_names, family_root, seed=seed,
                                                         planner=BASELINE), name))
                if lacam and bset.task == "mapf":
                    here.append(_suite_row(suite.run_setting(bset.task, n, map_names, family_root, seed=seed,
                                                             planner="lacam", lacam_iterations=lacam_iterations), name))
            batch = load_batch(family_root, bset, n, instances)
            if bset.family != "mazes":
                here.append({"set": name, "task": bset.task, "agents": n, "policy": BASELINE,
                             **evaluate_batch(batch, None, seed)})
            here.append({"set": name, "task": bset.task, "agents": n, "policy": "separ_greedy",
                         **evaluate_batch(batch, policies[bset.family], seed)})
            base = next(r for r in here if r["policy"] == BASELINE)
            for r in here:
                if bset.task == "mapf":
                    r[f"ratio_to_{BASELINE}"] = ratio(r["success"], base["success"])
                    r[f"soc_ratio_to_{BASELINE}"] = ratio(r["soc"], base["soc"])
                    log(f"    {r['policy']:14s} success {r['success']:.3f} SoC {r['soc']:.1f}")
                else:
                    r[f"ratio_to_{BASELINE}"] = ratio(r["throughput"], base["throughput"])
                    log(f"    {r['policy']:14s} throughput {r['throughput']:.3f}")
            rows += here
    return {
        "experiment": NAME,
        "settings": {"sets": sets, "agents": agents, "maps": maps, "root": str(root), "lacam": lacam,
                     "lacam_iterations": lacam_iterations, "seed": seed, "collision": "pogema_soft",
                     "metric": "one-shot: success (CSR), soc; lifelong: throughput = goals reached per step "
                               "(avg_throughput); means over instances"},
        "policies": {f: p.describe() for f, p in policies.items()},
        "rows": rows,
        "anchors": anchors_of(sets, anchors_path),
        "paper": PAPER,
    }


def _metric(bset: BenchmarkSet) -> str:
    return "success" if bset.task == "mapf" else "throughput"


def markdown(result: dict) -> str:
    """The result as Markdown: per set and N our policies, then the published ones (anchors)."""
    s = result["settings"]
    out = [f"# POGEMA benchmark ({s['maps']} instance(s) per point, collision pogema_soft)", "",
           f"Metric: {s['metric']}.", ""]
    for name in s["sets"]:
        bset, anchors = SETS[name], result["anchors"][name]
        rows = [r for r in result["rows"] if r["set"] == name]
        policies = list(dict.fromkeys(r["policy"] for r in rows))
        series = anchors.get("series", [])
        metric = _metric(bset)
        headers = ["N"] + [f"{p} {metric}" for p in policies]
        if bset.task == "mapf":
            headers += [f"{p} SoC" for p in policies]
        headers += [f"{a['method']}*" for a in series]
        table = []
        for n in s["agents"][name]:
            by = {r["policy"]: r for r in rows if r["agents"] == n}
            cells = [str(n)] + [by[p][metric] if p in by else None for p in policies]
            if bset.task == "mapf":
                cells += [f"{by[p]['soc']:.1f}" if p in by else None for p in policies]
            cells += [a["values"][a["agents"].index(n)] if n in a["agents"] else None for a in series]
            table.append(cells)
        steps = sorted({r["steps"] for r in rows})
        out += [f"## {name} ({', '.join(map(str, steps))} steps)", "", md_table(headers, table), ""]
        if series:
            sources: dict[str, list[str]] = {}
            for a in series:
                sources.setdefault(a["source"], []).append(a["method"])
            out += ["\\* published: " + "; ".join(f"{', '.join(m)}: {src}" for src, m in sources.items()), ""]
        elif not anchors.get("available"):
            out += [f"Published baselines: not available ({anchors.get('reason')}).", ""]
    pol = result["policies"]
    out += ["Policies: " + "; ".join(f"{f}: `{p['spec']}` (trained on {p['trained_map']}, {p['trained_task']})"
                                     for f, p in pol.items()), "", result["paper"], ""]
    return "\n".join(out)


def plot(result: dict, path: str) -> Optional[str]:
    """One panel per (set, metric): success and SoC one-shot, throughput lifelong; ours solid,
    the anchors dashed and labelled with their source."""
    s = result["settings"]
    panels = []
    for name in s["sets"]:
        bset, anchors = SETS[name], result["anchors"][name]
        rows = [r for r in result["rows"] if r["set"] == name]
        policies = list(dict.fromkeys(r["policy"] for r in rows))
        xticks = sorted(set(s["agents"][name]) | {n for a in anchors.get("series", []) for n in a["agents"]})
        keys = [("success", "success rate (CSR)", True, (-0.02, 1.02)), ("soc", "sum of costs", False, (0, None))] \
            if bset.task == "mapf" else [("throughput", "goals per step", True, (0, None))]
        for key, label, with_anchors, ylim in keys:
            series = [plotting.Series(p, [r["agents"] for r in rows if r["policy"] == p],
                                      [r[key] for r in rows if r["policy"] == p]) for p in policies]
            if with_anchors:
                series += [plotting.Series(a["label"], a["agents"], a["values"], anchor=True)
                           for a in anchors.get("series", [])]
            panels.append(plotting.Panel(f"{name}: {label}", "agents", label, series, logx=True, xticks=xticks,
                                         ylim=ylim))
    return plotting.line_plot(path, panels, f"POGEMA benchmark, {s['maps']} instance(s) per point "
                                            "(dashed: published, with source)", ncols=2)
