"""Decoder cost per joint action vs number of agents: KV-cached scan vs full recompute.

Times only the decoder (the encoder's ô is shared by both and is random here): ms per joint
action for B environments, median of repeats after one excluded warm-up (compile) call, every
call ended by ``block_until_ready``. The two implementations are

  * cached   — :func:`separ_jax.model.decoding.decode_cached`: one ``lax.scan`` step per agent,
               keys/values appended to per-block caches;
  * full     — :func:`separ_jax.model.decoding.decode_full_recompute`: the public MAT / Mava way,
               the whole decoder re-run over all N positions for each agent (also a ``lax.scan``,
               so it compiles once).

Both decode the same sampled joint action (checked). The slow full recompute stops repeating once
its timed runs pass ``--full-budget`` seconds per point (at least 3 runs, or 1 if one run alone
exceeds the budget); the runs actually made are reported. Reported: the ratio full / cached per N,
and the exponent k of a least-squares fit ``time ∝ N^k`` over N in 64..512.
Goals: cached >= 20x faster than full at N=256; k <= 1.5 for the tiny preset.

    python benchmarks/decode_scaling.py [--presets tiny,paper] [--agents 32,64,128,256,512]
                                        [--batch 1] [--repeats 21] [--full-budget 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from benchmarks.machine_info import describe, machine


def _time(fn, args, repeats: int, budget_s: float) -> tuple[float, float, int, object]:
    """(median ms, min ms, runs, output) of ``fn(*args)`` over up to ``repeats`` runs after a
    warm-up; runs stop early once the timed part would exceed ``budget_s`` seconds (>= 3 runs
    unless a single run already takes longer than the budget)."""
    import jax

    out = jax.block_until_ready(fn(*args))  # compile + first run, excluded
    times = []
    while len(times) < repeats:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        if len(times) >= 3 and sum(times) + times[-1] > budget_s:
            break
        if times[0] > budget_s:
            break
    return 1e3 * statistics.median(times), 1e3 * min(times), len(times), out


def _fit_exponent(ns: list[int], ms: list[float]) -> float | None:
    import numpy as np

    pts = [(n, t) for n, t in zip(ns, ms) if 64 <= n <= 512]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(x, y, 1)[0])


def run(presets: list[str], agents: list[int], batch: int, repeats: int, full_budget: float,
        log=print) -> dict:
    import jax
    import jax.numpy as jnp

    from separ_jax.model import SeparModel, make_config, random_order

    results, fits = [], {}
    for preset in presets:
        model = SeparModel(make_config(preset))
        params = model.init(jax.random.PRNGKey(0))
        cached = jax.jit(lambda p, r, m, o, k: model.decode(p, r, m, o, k))
        full = jax.jit(lambda p, r, m, o, k: model.decode_full_recompute(p, r, m, o, k))
        rows = []
        for n in agents:
            kr, ko, ks = jax.random.split(jax.random.PRNGKey(n), 3)
            rep = jax.random.normal(kr, (batch, n, model.config.d_model), jnp.float32)
            mask = jnp.ones((batch, n), bool)
            order = random_order(ko, batch, n)
            args = (params, rep, mask, order, ks)
            t_c, min_c, r_c, out_c = _time(cached, args, repeats, budget_s=10.0)
            t_f, min_f, r_f, out_f = _time(full, args, repeats, budget_s=full_budget)
            same = bool(jnp.all(out_c.actions == out_f.actions))
            dlogp = float(jnp.max(jnp.abs(out_c.log_probs - out_f.log_probs)))
            row = {"preset": preset, "n_agents": n, "batch": batch, "cached_ms": t_c,
                   "full_ms": t_f, "ratio": t_f / t_c, "cached_min_ms": min_c,
                   "full_min_ms": min_f, "cached_repeats": r_c,
                   "full_repeats": r_f, "same_actions": same, "max_logp_diff": dlogp}
            rows.append(row)
            log(f"  {preset:6s} N={n:4d}  cached {t_c:9.2f} ms  full {t_f:10.2f} ms  "
                f"x{t_f / t_c:7.1f}  (repeats {r_c}/{r_f}, same actions: {same})")
        results += rows
        ns = [r["n_agents"] for r in rows]
        fits[preset] = {"k_cached": _fit_exponent(ns, [r["cached_ms"] for r in rows]),
                        "k_full": _fit_exponent(ns, [r["full_ms"] for r in rows])}
    goals = {}
    at256 = [r for r in results if r["n_agents"] == 256]
    if at256:
        goals["ratio_at_256_ge_20"] = {r["preset"]: r["ratio"] >= 20 for r in at256}
    if "tiny" in fits and fits["tiny"]["k_cached"] is not None:
        goals["tiny_k_cached_le_1.5"] = fits["tiny"]["k_cached"] <= 1.5
    return {"machine": machine(), "batch": batch, "repeats": repeats, "results": results,
            "fits": fits, "goals": goals}


def table(report: dict) -> str:
    lines = ["| preset | N | cached ms | full-recompute ms | full / cached |",
             "|---|---|---|---|---|"]
    for r in report["results"]:
        lines.append(f"| {r['preset']} | {r['n_agents']} | {r['cached_ms']:.2f} | "
                     f"{r['full_ms']:.1f} | {r['ratio']:.1f}x |")
    lines.append("")
    for preset, f in report["fits"].items():
        kc = "n/a" if f["k_cached"] is None else f"{f['k_cached']:.2f}"
        kf = "n/a" if f["k_full"] is None else f"{f['k_full']:.2f}"
        lines.append(f"{preset}: fit time ∝ N^k over N=64..512: k_cached = {kc}, k_full = {kf}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,paper")
    ap.add_argument("--agents", default="32,64,128,256,512")
    ap.add_argument("--batch", type=int, default=1, help="environments per joint action (B)")
    ap.add_argument("--repeats", type=int, default=21,
                    help="timed runs per point (median reported)")
    ap.add_argument("--full-budget", type=float, default=10.0,
                    help="seconds of timed full-recompute runs per point (caps repeats)")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    a = ap.parse_args(argv)
    presets = [p for p in a.presets.split(",") if p]
    agents = [int(n) for n in a.agents.split(",") if n]
    log = (lambda *_: None) if a.json else print
    if not a.json:
        m = machine()
        print(f"machine: {describe(m)}; batch B={a.batch}, "
              f"median of <= {a.repeats} repeats, warm-up excluded")
    report = run(presets, agents, a.batch, a.repeats, a.full_budget, log)
    if a.json:
        print(json.dumps(report))
    else:
        print()
        print(table(report))
        print("goals:", json.dumps(report["goals"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
