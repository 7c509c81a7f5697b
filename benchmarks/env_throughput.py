"""Environment throughput: agent-steps per second, ours against pogema 1.4, in one run.

Setting: the POGEMA warehouse map (``wfi_warehouse``, 33x46, from ``../shared/maps``), lifelong
MAPF with random goals, random actions, the ``soft`` collision rule on both sides (ours:
``pogema_soft``), observations off on both sides (pogema computes its observation inside
``step``; we replace that method on the instance with one that returns nothing, so both sides
time the dynamics and goal bookkeeping only).

Ours: the rollout engine (``env.rollout.make_rollout`` with ``ReplayPolicy`` playing the
pre-drawn actions), one ``jax.jit`` of a ``lax.scan`` over ``--steps`` steps of
``vmap(env.step)`` over B environments. Pogema: one environment, a Python loop. On both sides the random actions are
drawn beforehand with numpy and not timed. The first call (compile) is excluded; our figure is
the median of ``--repeats`` timed calls.

    python benchmarks/env_throughput.py [--json] [--agents 64 256] [--batch B] [--obs]

``--obs`` adds a second comparison in the same run, observations on both sides, computed every
step: ours the 13-channel SePar observation (``env.observation.observe``: 13 x 11 x 11 per
agent, bfloat16) of every agent of every environment, materialised every step (on CPU one
element of it feeds a checksum, which keeps the whole buffer: see ``ours_obs``); pogema its
default observation (obs_radius 5: 3 x 11 x 11 per agent, float32; its own ``_obs`` left in
place). Same map, agent counts and random actions; the rows gain ``ours_obs``, ``pogema_obs``
and ``ratio_vs_pogema_obs``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

from benchmarks.machine_info import describe, machine

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_MAPS = REPO.parent / "shared" / "maps" / "warehouse" / "maps.yaml"


def ours(grid_map, n: int, batch: int, steps: int, repeats: int) -> dict:
    import jax
    import jax.numpy as jnp

    from env.environment import Environment
    from env.types import EnvConfig

    env = Environment(grid_map, EnvConfig(num_agents=n, max_steps=10**9, task="lmapf", collision="pogema_soft"), distances=False)

    from env.rollout import ReplayPolicy, RolloutState, make_rollout

    # The rollout engine with the pre-drawn actions as the policy's parameters (the same actions
    # pogema gets), so the figure is the engine's own per-step cost.
    replay = ReplayPolicy()
    rollout = make_rollout(env, replay, steps)

    @jax.jit
    def run(params, key, actions, states):
        start = RolloutState(env=states, policy=replay.init(jax.random.split(key, batch)))
        final, _ = rollout(actions, params, None, start, key)
        return jnp.sum(final.env.goals_reached)

    rng = np.random.default_rng(0)
    draws = [jnp.asarray(rng.integers(0, 5, size=(steps, batch, n), dtype=np.int8)) for _ in range(repeats + 1)]
    states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), batch), env.params)
    run(env.params, jax.random.key(0), draws[0], states).block_until_ready()  # compile
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        run(env.params, jax.random.key(r + 1), draws[r + 1], states).block_until_ready()
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    return {"agent_steps_per_s": n * batch * steps / t, "seconds": t, "batch": batch, "steps": steps}


def pogema_side(grid_text: str, n: int, steps: int) -> dict:
    from pogema import GridConfig, pogema_v0

    config = GridConfig(map=grid_text, num_agents=n, collision_system="soft", on_target="restart",
                        max_episode_steps=10**9, obs_radius=5, seed=0)
    env = pogema_v0(config)
    env.reset()
    env.unwrapped._obs = lambda: None  # observations off, as on our side
    actions = np.random.default_rng(0).integers(0, 5, size=(steps, n)).tolist()
    for a in actions[:10]:
        env.step(a)
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    t = time.perf_counter() - t0
    return {"agent_steps_per_s": n * steps / t, "seconds": t, "steps": steps}


def ours_obs(grid_map, n: int, batch: int, steps: int, repeats: int, fov: int = 11) -> dict:
    """Our rollout as in :func:`ours`, plus the 13-channel observation of every agent every step."""
    import jax
    import jax.numpy as jnp

    from env.environment import Environment
    from env.observation import make_observation_tables
    from env.types import EnvConfig

    env = Environment(grid_map, EnvConfig(num_agents=n, max_steps=10**9, task="lmapf", collision="pogema_soft"))
    tables = make_observation_tables(env)
    cpu = jax.default_backend() == "cpu"

    from env.rollout import ReplayPolicy, RolloutState, make_rollout

    def consume(record):
        bits = jax.lax.bitcast_convert_type(record.obs, jnp.uint16).astype(jnp.uint32)
        # On CPU observe writes the whole [B, N, 13, m, m] buffer in one conditional branch (see
        # env.observation._in_own_loop), which XLA cannot compute in part, so one element keeps
        # all of it; a full reduction here would cost more than the observation itself (XLA:CPU
        # reduces with scalar loops).
        return bits[0, 0, 0, 0, 0] if cpu else jnp.sum(bits)

    replay = ReplayPolicy(observation_fov=fov)  # the engine observes every step for it
    rollout = make_rollout(env, replay, steps, emit=consume)

    @jax.jit
    def run(params, tables, key, actions, states):
        start = RolloutState(env=states, policy=replay.init(jax.random.split(key, batch)))
        final, check = rollout(actions, params, tables, start, key)
        return jnp.sum(final.env.goals_reached), jnp.sum(check)

    rng = np.random.default_rng(0)
    draws = [jnp.asarray(rng.integers(0, 5, size=(steps, batch, n), dtype=np.int8)) for _ in range(repeats + 1)]
    states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.key(0), batch), env.params)
    jax.block_until_ready(run(env.params, tables, jax.random.key(0), draws[0], states))  # compile
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(env.params, tables, jax.random.key(r + 1), draws[r + 1], states))
        times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    return {"agent_steps_per_s": n * batch * steps / t, "seconds": t, "batch": batch, "steps": steps,
            "channels": 13, "fov": fov, "dtype": "bfloat16", "consumer": "one element" if cpu else "sum"}


def pogema_obs_side(grid_text: str, n: int, steps: int) -> dict:
    """Pogema as in :func:`pogema_side`, with its default observation computed every step."""
    from pogema import GridConfig, pogema_v0

    config = GridConfig(map=grid_text, num_agents=n, collision_system="soft", on_target="restart",
                        max_episode_steps=10**9, obs_radius=5, seed=0)
    env = pogema_v0(config)
    obs, _ = env.reset()
    actions = np.random.default_rng(0).integers(0, 5, size=(steps, n)).tolist()
    for a in actions[:10]:
        env.step(a)
    t0 = time.perf_counter()
    for a in actions:
        obs, *_ = env.step(a)
    t = time.perf_counter() - t0
    return {"agent_steps_per_s": n * steps / t, "seconds": t, "steps": steps,
            "channels": int(np.asarray(obs[0]).shape[0]), "fov": int(np.asarray(obs[0]).shape[-1]), "dtype": str(np.asarray(obs[0]).dtype)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--agents", type=int, nargs="+", default=[64, 256])
    p.add_argument("--batch", type=int, default=None,
                   help="B environments for ours (default: 65536 // agents, i.e. 64k agents per step, "
                        "where a sweep of B on this machine levelled off)")
    p.add_argument("--steps", type=int, default=64, help="steps per timed call (ours)")
    p.add_argument("--pogema-steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--maps", default=str(DEFAULT_MAPS), help="POGEMA maps.yaml holding wfi_warehouse")
    p.add_argument("--obs", action="store_true", help="also compare with observations on (see the module docstring)")
    p.add_argument("--obs-batch", type=int, default=None,
                   help="B environments for ours with observations (default: 4096 // agents, at least 4)")
    p.add_argument("--obs-steps", type=int, default=32, help="steps per timed call, ours with observations")
    p.add_argument("--pogema-obs-steps", type=int, default=300, help="steps timed, pogema with observations")
    args = p.parse_args(argv)

    from env.errors import InputError
    from env.maps import load_pogema_map, load_yaml

    try:
        grid_map = load_pogema_map(args.maps, "wfi_warehouse")
        grid_text = load_yaml(args.maps)["wfi_warehouse"]
    except InputError as e:
        print(f"env_throughput: error: {e}", file=sys.stderr)
        return 2
    result = {"machine": machine(), "map": f"wfi_warehouse {grid_map.height}x{grid_map.width}", "rows": []}
    for n in args.agents:
        o = ours(grid_map, n, args.batch or max(16, 65536 // n), args.steps, args.repeats)
        ref = pogema_side(grid_text, n, args.pogema_steps)
        result["rows"].append({"agents": n, "ours": o, "pogema": ref, "ratio_vs_pogema": o["agent_steps_per_s"] / ref["agent_steps_per_s"]})
    result["ratio_vs_pogema"] = {str(r["agents"]): r["ratio_vs_pogema"] for r in result["rows"]}
    if args.obs:
        for r in result["rows"]:
            n = r["agents"]
            r["ours_obs"] = ours_obs(grid_map, n, args.obs_batch or max(4, 4096 // n), args.obs_steps, args.repeats)
            r["pogema_obs"] = pogema_obs_side(grid_text, n, args.pogema_obs_steps)
            r["ratio_vs_pogema_obs"] = r["ours_obs"]["agent_steps_per_s"] / r["pogema_obs"]["agent_steps_per_s"]
        result["ratio_vs_pogema_obs"] = {str(r["agents"]): r["ratio_vs_pogema_obs"] for r in result["rows"]}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"machine: {describe(result['machine'])}")
    print(f"map: {result['map']}, random actions, soft collisions, observations off")
    print(f"{'agents':>6} {'ours agent-steps/s':>20} {'B':>5} {'pogema agent-steps/s':>22} {'ratio':>8}")
    for r in result["rows"]:
        print(f"{r['agents']:>6} {r['ours']['agent_steps_per_s']:>20,.0f} {r['ours']['batch']:>5} "
              f"{r['pogema']['agent_steps_per_s']:>22,.0f} {r['ratio_vs_pogema']:>7.1f}x")
    if args.obs:
        print("observations on, every step: ours 13 x 11 x 11 bfloat16 (env.observation), pogema its default 3 x 11 x 11 float32")
        print(f"{'agents':>6} {'ours agent-steps/s':>20} {'B':>5} {'pogema agent-steps/s':>22} {'ratio':>8}")
        for r in result["rows"]:
            print(f"{r['agents']:>6} {r['ours_obs']['agent_steps_per_s']:>20,.0f} {r['ours_obs']['batch']:>5} "
                  f"{r['pogema_obs']['agent_steps_per_s']:>22,.0f} {r['ratio_vs_pogema_obs']:>7.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
