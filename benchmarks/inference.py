"""Inference cost per environment-step vs number of agents: the SePar policy beside PIBT.

For each N this resets ``--batch`` MAPD instances on ``--map`` (the same instances for both
policies, :func:`env.rollout.reset_episodes`) and times one decision of

  * SePar: :class:`separ_jax.policy.SeparPolicy` greedy, with the training default's decoding
    order (``commit``: PIBT's commit order, so one PIBT plan is part of SePar's decision), the
    network (CNN + LSTM + encoder) and cached autoregressive decoding with the bound tokens and
    the shield — everything but the observation, which is timed on its own;
  * PIBT: :class:`experts.policies.PIBTPolicy` (one plan per environment).

Each timed call is jitted, excluded from timing on its first (compiling) run and ended by
``block_until_ready``; the median of ``--repeats`` runs divided by ``--batch`` is the
per-environment-step figure. The parameters are a fresh initialisation (the cost does not depend
on their values). Reported per N: ``separ_ms_per_env_step``, ``pibt_ms_per_env_step``,
``observe_ms_per_env_step`` and the ratio SePar / PIBT, and the exponent k of a least-squares
fit ``time ∝ N^k`` over the N given. Goal (issue 12): SePar <= 3 ms per environment-step at
128 agents on the 2-core CPU; the paper presents its per-step time as linear in N.

``--pieces`` also times the parts of SePar's decision on their own, each jitted separately
(``pieces_ms_per_env_step``: ``commit_plan`` — PIBT's plan with its commit order —, ``cnn`` —
the feature extractor's CNN + FC —, ``features`` — CNN + LSTM —, ``encoder`` — the MAT encoder
from the LSTM output — and ``decode`` — cached decoding with bound tokens and the shield, from
ô); they add up to about the whole, less the fusion across them.

    python benchmarks/inference.py [--agents 32 64 128 256 512] [--batch 1] [--preset tiny]
                                   [--map warehouse_small] [--repeats 11] [--pieces] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

from benchmarks.machine_info import describe, machine


def _median_ms(fn, args, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # compile + first run, excluded
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _fit_exponent(ns: list[int], ms: list[float]) -> float | None:
    import numpy as np

    if len(ns) < 2:
        return None
    return float(np.polyfit(np.log(ns), np.log(ms), 1)[0])


def measure(agents: int, batch: int, preset: str, map_name: str, order: str, repeats: int,
            pieces: bool = False, decoding: str = "scan", checkpoint: str | None = None) -> dict:
    """One row: ms per environment-step of SePar, PIBT and the observation at N = ``agents``
    (with ``pieces``, also the parts of SePar's decision timed on their own), SePar decoding by
    ``decoding`` (``scan`` | ``jacobi``), for the policy in ``checkpoint`` (any spec
    :func:`separ_jax.policy_io.load_policy` reads) or a fresh initialisation of the ``preset``
    network (the training defaults' bind and shield, m = 11)."""
    import jax

    from separ_jax.config import ModelSettings
    from separ_jax.model.api import SeparModel

    if checkpoint:
        from separ_jax.policy_io import load_policy

        config, params = load_policy(checkpoint)
        settings = dataclasses.replace(config.model, decoding=decoding)
        fov, preset = config.env.fov, settings.preset
        model = SeparModel(settings.model_config(fov))
    else:
        fov = 11
        model = SeparModel(ModelSettings(preset=preset, decoding=decoding).model_config(fov))
        params = model.init(jax.random.PRNGKey(0), agents)
    row = measure_model(model, params, agents, batch, map_name, order, repeats, pieces, fov=fov,
                        preset=preset)
    row["checkpoint"] = checkpoint or None
    return row


def measure_model(model, params, agents: int, batch: int, map_name: str, order: str, repeats: int,
                  pieces: bool = False, fov: int = 11, preset: str | None = None) -> dict:
    """:func:`measure`'s row for a given network: ``model`` a :class:`separ_jax.model.api.SeparModel`,
    ``params`` its parameters (e.g. a trained policy's, :func:`separ_jax.policy_io.load_policy`),
    ``fov`` the side m of the observation it reads, ``preset`` the label of the row's ``preset``.
    Times in ms per environment-step (median of ``repeats`` / ``batch``), compile excluded."""
    import jax
    import jax.numpy as jnp

    from env.environment import Environment
    from env.map_specs import load_map
    from env.observation import make_observation_tables, observe_batch
    from env.rollout import reset_episodes
    from env.types import EnvConfig
    from experts.policies import PIBTPolicy
    from experts import pibt
    from separ_jax.model.network import SeparNetwork
    from separ_jax.policy import SeparPolicy, geometry_of

    env = Environment(load_map(map_name), EnvConfig(num_agents=agents, task="mapd"))
    tables = make_observation_tables(env)
    separ = SeparPolicy(model, agents, fov, order=order, mode="greedy")
    pibt_policy = PIBTPolicy(agents)
    keys = jax.random.split(jax.random.PRNGKey(agents), batch)
    start, _ = reset_episodes(env, separ, keys, env.params)
    pibt_state = pibt_policy.init(keys)
    step_keys = jax.random.split(jax.random.PRNGKey(1), 2)

    observe = jax.jit(lambda ep, s: observe_batch(ep, s, tables, fov))
    obs = observe(env.params, start.env)
    separ_act = jax.jit(lambda p, ep, s, o, ps: separ.act(p, ep, s, o, ps, step_keys)[0])
    pibt_act = jax.jit(lambda ep, s, ps: pibt_policy.act(None, ep, s, None, ps, step_keys)[0])
    separ_ms = _median_ms(separ_act, (params, env.params, start.env, obs, start.policy), repeats) / batch
    pibt_ms = _median_ms(pibt_act, (env.params, start.env, pibt_state), repeats) / batch
    observe_ms = _median_ms(observe, (env.params, start.env), repeats) / batch
    row = {"agents": agents, "batch": batch, "preset": preset, "map": map_name, "order": order,
           "decoding": model.config.decoding,
           "separ_ms_per_env_step": separ_ms, "pibt_ms_per_env_step": pibt_ms,
           "observe_ms_per_env_step": observe_ms, "separ_over_pibt": separ_ms / pibt_ms}
    if pieces:
        st = start.policy
        plan = jax.jit(lambda ep, s, e: jax.vmap(pibt.plan_with_order, in_axes=(None, 0, 0))(ep, s, e)[:2])
        cnn = jax.jit(lambda p, o: model.network.apply(p, o, method=SeparNetwork.embed))
        feats = jax.jit(lambda p, o, c, r: model.features(p, o, c, r).z)
        encoder = jax.jit(lambda p, z, m: model.network.apply(p, z, m, method=SeparNetwork.encode)[0])
        labels, commit = plan(env.params, start.env, st.expert)
        z = feats(params, obs, st.carry, st.reset)
        mask = jnp.ones(commit.shape, bool)
        rep = encoder(params, z, mask)
        geometry = geometry_of(env.params, start.env) if model.config.uses_geometry else None
        # PIBT's plan is the Jacobi guess, as in SeparPolicy (ignored by the scan).
        decode = jax.jit(lambda p, r, m, o, g, l: model.decode(p, r, m, o, None, True, g, l).actions)
        row["pieces_ms_per_env_step"] = {
            "commit_plan": _median_ms(plan, (env.params, start.env, st.expert), repeats) / batch,
            "cnn": _median_ms(cnn, (params, obs), repeats) / batch,
            "features": _median_ms(feats, (params, obs, st.carry, st.reset), repeats) / batch,
            "encoder": _median_ms(encoder, (params, z, mask), repeats) / batch,
            "decode": _median_ms(decode, (params, rep, mask, commit, geometry, labels), repeats) / batch}
        if model.config.decoding == "jacobi":
            from separ_jax.model.decoding import decode_jacobi

            passes = jax.jit(lambda p, r, m, o, g, l: decode_jacobi(model.network, p, r, m, o, None, True, g, l)[1])
            row["jacobi_passes"] = int(passes(params, rep, mask, commit, geometry, labels))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, nargs="+", default=[32, 64, 128, 256, 512], metavar="N")
    ap.add_argument("--batch", type=int, default=1, help="environments decided together (B)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--map", default="warehouse_small")
    ap.add_argument("--order", default="commit", help="SePar's decoding order (default: commit)")
    ap.add_argument("--decoding", nargs="+", default=["scan"], choices=["scan", "jacobi"],
                    help="SePar's decoding (model.decoding), one row per value: scan (one cached "
                         "step per agent, the baseline) and/or jacobi (teacher-forced passes to "
                         "the fixed point; the same actions)")
    ap.add_argument("--checkpoint", default="",
                    help="a trained policy (run dir, checkpoint, policy file or pretrained:NAME); "
                         "default: a fresh initialisation of --preset")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--pieces", action="store_true",
                    help="also time the parts of SePar's decision on their own")
    ap.add_argument("--json", action="store_true", help="print one JSON object only")
    a = ap.parse_args(argv)
    if a.batch < 1 or a.repeats < 1 or any(n < 1 for n in a.agents):
        print("inference: error: --agents, --batch and --repeats must be positive", file=sys.stderr)
        return 2
    from env.errors import InputError

    log = (lambda *_: None) if a.json else print
    m = machine()
    log(f"machine: {describe(m)}; B={a.batch}, median of {a.repeats} runs, compile excluded")
    rows = []
    try:
        for n in a.agents:
            for decoding in a.decoding:
                r = measure(n, a.batch, a.preset, a.map, a.order, a.repeats, a.pieces, decoding,
                            a.checkpoint or None)
                rows.append(r)
                log(f"  N={n:4d} {decoding:6s} SePar {r['separ_ms_per_env_step']:8.2f} ms  PIBT "
                    f"{r['pibt_ms_per_env_step']:7.3f} ms  observe {r['observe_ms_per_env_step']:7.3f} ms  "
                    f"SePar/PIBT x{r['separ_over_pibt']:.0f}"
                    + (f"  passes {r['jacobi_passes']}" if "jacobi_passes" in r else ""))
            if a.pieces:
                log("          pieces (ms): " + "  ".join(
                    f"{k} {v:.2f}" for k, v in r["pieces_ms_per_env_step"].items()))
    except (InputError, ValueError) as e:
        print(f"inference: error: {e}", file=sys.stderr)
        return 2
    fits, goals = {}, {}
    for decoding in a.decoding:
        mine = [r for r in rows if r["decoding"] == decoding]
        ns = [r["agents"] for r in mine]
        fits[decoding] = {"k_separ": _fit_exponent(ns, [r["separ_ms_per_env_step"] for r in mine]),
                          "k_pibt": _fit_exponent(ns, [r["pibt_ms_per_env_step"] for r in mine])}
        at128 = [r for r in mine if r["agents"] == 128]
        if at128:
            goals[f"separ_le_3ms_at_128_{decoding}"] = at128[0]["separ_ms_per_env_step"] <= 3.0
    if len(a.decoding) == 1:  # the original flat keys
        fits = fits[a.decoding[0]]
        goals = {"separ_le_3ms_at_128": v for v in goals.values()}
    report = {"machine": m, "rows": rows, "fits": fits, "goals": goals}
    if a.json:
        print(json.dumps(report))
        return 0
    print()
    print("| N | decoding | SePar ms / env-step | PIBT ms / env-step | observation ms | SePar / PIBT |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['agents']} | {r['decoding']} | {r['separ_ms_per_env_step']:.2f} | "
              f"{r['pibt_ms_per_env_step']:.3f} | {r['observe_ms_per_env_step']:.3f} | "
              f"{r['separ_over_pibt']:.0f}x |")
    if a.pieces:
        names = list(rows[0]["pieces_ms_per_env_step"]) if rows else []
        print("\n| N | decoding | " + " | ".join(f"{k} ms" for k in names) + " |")
        print("|---|---|" + "---|" * len(names))
        for r in rows:
            print(f"| {r['agents']} | {r['decoding']} | " + " | ".join(
                f"{r['pieces_ms_per_env_step'][k]:.2f}" for k in names) + " |")
    print("\nfit time ∝ N^k:", json.dumps(fits))
    print("goals:", json.dumps(goals))
    return 0


if __name__ == "__main__":
    sys.exit(main())
