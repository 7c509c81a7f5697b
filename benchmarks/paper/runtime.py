"""Per-step decision time against the number of agents: SePar (network + decoding) and PIBT in
the same run, with the fitted exponent k of ``time ∝ N^k`` (the paper's Fig. "mapd_results" c,
which compares SePar with LaCAM2 and says SePar's time grows linearly in N).

Each row is :func:`benchmarks.inference.measure_model` on the trained policy's network (its own
preset, bind, shield, field of view and decoding order): one greedy decision of B MAPD
environments, jitted, compile excluded, median of ``repeats`` runs / B; PIBT's plan and the
observation timed beside it on the same states. k is the least-squares slope of log time
against log N (:func:`benchmarks.inference._fit_exponent`).
"""

from __future__ import annotations

import argparse
from typing import Callable, Optional

from .common import AGENTS_RANGE, EPISODES_RANGE, TrainedPolicy, check_counts, load_trained, md_table, pick
from . import plotting

NAME = "runtime"
DEFAULT_CHECKPOINT = "pretrained:warehouse_small"
FULL = {"agents": [32, 64, 128, 256, 512], "repeats": 11}
QUICK = {"agents": [32, 64], "repeats": 3}
PAPER = ("SePar paper: SePar's average inference time per step scales linearly with N and does not depend on the "
         "map; LaCAM2's planning time per step grows superlinearly")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The experiment's own flags."""
    p.add_argument("--agents", type=int, nargs="+", metavar="N",
                   help=f"agent counts (default {FULL['agents']}; --quick {QUICK['agents']})")
    p.add_argument("--map", default="warehouse_small", help="the map (default warehouse_small)")
    p.add_argument("--batch", type=int, default=1, metavar="B", help="environments decided together (default 1)")
    p.add_argument("--repeats", type=int, metavar="R",
                   help=f"timed runs per point, the median is kept (default {FULL['repeats']}; "
                        f"--quick {QUICK['repeats']})")
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, metavar="SPEC",
                   help=f"the trained policy (default {DEFAULT_CHECKPOINT})")


def settings(args: argparse.Namespace) -> dict:
    """The run's settings from the flags (``--quick`` defaults where a flag is absent), checked."""
    base = QUICK if args.quick else FULL
    return {"agents": check_counts("--agents", pick(args.agents, base["agents"]), *AGENTS_RANGE),
            "map": args.map, "batch": check_counts("--batch", args.batch, *EPISODES_RANGE)[0],
            "repeats": check_counts("--repeats", pick(args.repeats, base["repeats"]), 1, 1000)[0],
            "checkpoint": args.checkpoint}


def execute(args: argparse.Namespace, log: Callable = lambda *_: None) -> dict:
    """Loads the checkpoint, then :func:`run`."""
    s = settings(args)
    return run(load_trained(s["checkpoint"]), s["agents"], s["map"], s["batch"], s["repeats"], log)


def run(policy: TrainedPolicy, agents: list[int], map_name: str = "warehouse_small", batch: int = 1,
        repeats: int = 11, log: Callable = lambda *_: None) -> dict:
    """The experiment (see the module docstring).

    Returns the JSON object: ``settings``, ``policy``, ``rows`` (one per N: ``agents``,
    ``separ_ms_per_env_step`` [ms, network + decoding, PIBT's commit order included when the
    policy decodes in it], ``pibt_ms_per_env_step``, ``observe_ms_per_env_step``,
    ``separ_with_observe_ms_per_env_step``, ``separ_over_pibt`` and the row facts of
    :func:`benchmarks.inference.measure_model`), ``fits`` (``k_separ``, ``k_pibt``,
    ``k_separ_with_observe``: exponents, ``None`` with fewer than two N), ``anchors``, ``paper``.
    """
    from benchmarks import inference
    from separ_jax.model.api import SeparModel

    cfg = policy.config
    model = SeparModel(cfg.model.model_config(cfg.env.fov))
    rows = []
    for n in agents:
        row = inference.measure_model(model, policy.params, n, batch, map_name, cfg.loss.order, repeats,
                                      fov=cfg.env.fov, preset=cfg.model.preset)
        row["separ_with_observe_ms_per_env_step"] = row["separ_ms_per_env_step"] + row["observe_ms_per_env_step"]
        rows.append(row)
        log(f"  N={n:4d}  SePar {row['separ_ms_per_env_step']:8.2f} ms  PIBT {row['pibt_ms_per_env_step']:7.3f} ms  "
            f"observe {row['observe_ms_per_env_step']:7.3f} ms")
    ns = [r["agents"] for r in rows]
    fit = lambda key: inference._fit_exponent(ns, [r[key] for r in rows])
    return {
        "experiment": NAME,
        "settings": {"agents": agents, "map": map_name, "batch": batch, "repeats": repeats, "task": "mapd",
                     "metric": "ms per environment-step of one greedy decision (median of repeats / batch), "
                               "compile excluded"},
        "policy": policy.describe(),
        "rows": rows,
        "fits": {"k_separ": fit("separ_ms_per_env_step"), "k_pibt": fit("pibt_ms_per_env_step"),
                 "k_separ_with_observe": fit("separ_with_observe_ms_per_env_step")},
        "anchors": {"available": False, "reason": "../shared/anchors has no runtime rows (the paper's LaCAM2 "
                                                  "timings were on an AMD EPYC 7H12 + RTX 3090, not published per N)"},
        "paper": PAPER,
    }


def markdown(result: dict) -> str:
    """The result as Markdown: ms per env-step per N and the fitted exponents."""
    s, p, k = result["settings"], result["policy"], result["fits"]
    kk = lambda x: "n/a" if x is None else f"{x:.2f}"
    out = [f"# Decision time per environment-step vs agents ({s['map']}, B = {s['batch']}, median of {s['repeats']})",
           "", f"Policy: `{p['spec']}` (model {p['preset']}, bind {p['bind']}, shield {p['shield']}, "
               f"order {p['order']}).",
           "", md_table(["N", "SePar ms", "observation ms", "SePar + observation ms", "PIBT ms", "SePar / PIBT"],
                        [[str(r["agents"]), f"{r['separ_ms_per_env_step']:.2f}", f"{r['observe_ms_per_env_step']:.3f}",
                          f"{r['separ_with_observe_ms_per_env_step']:.2f}", f"{r['pibt_ms_per_env_step']:.3f}",
                          f"{r['separ_over_pibt']:.1f}x"] for r in result["rows"]]),
           "", f"Fit time ∝ N^k over N = {s['agents']}: SePar k = {kk(k['k_separ'])}, SePar + observation "
               f"k = {kk(k['k_separ_with_observe'])}, PIBT k = {kk(k['k_pibt'])}.",
           "", f"Published baselines: {result['anchors']['reason']}.", "", result["paper"], ""]
    return "\n".join(out)


def plot(result: dict, path: str) -> Optional[str]:
    """Log-log ms per env-step vs N (SePar, SePar + observation, PIBT), with a ∝ N reference."""
    rows, k = result["rows"], result["fits"]
    ns = [r["agents"] for r in rows]
    kk = lambda x: "" if x is None else f", k = {x:.2f}"
    series = [plotting.Series(f"SePar network + decoding{kk(k['k_separ'])}", ns,
                              [r["separ_ms_per_env_step"] for r in rows]),
              plotting.Series(f"SePar + observation{kk(k['k_separ_with_observe'])}", ns,
                              [r["separ_with_observe_ms_per_env_step"] for r in rows]),
              plotting.Series(f"PIBT{kk(k['k_pibt'])}", ns, [r["pibt_ms_per_env_step"] for r in rows])]
    if rows:
        first = rows[0]["separ_ms_per_env_step"]
        series.append(plotting.Series("∝ N (the paper: SePar linear in N)", ns, [first * n / ns[0] for n in ns],
                                      anchor=True))
    panel = plotting.Panel(f"{result['settings']['map']}, model {result['policy']['preset']}", "agents",
                           "ms per environment-step", series, logx=True, logy=True, xticks=ns)
    return plotting.line_plot(path, [panel], "Decision time per step vs agents (compile excluded)", ncols=1)
