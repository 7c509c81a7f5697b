"""PIBT's agreement with the observation's shortest-path move, and its throughput, per tie-break.

A policy trained on PIBT's labels sees, in its observation, each agent's shortest-path move
(channels 6-9, :func:`env.paths.shortest_path_action`: among the moves that bring the agent
closer to its goal, the lowest action index). Where PIBT's label differs from that move for no
reason the observation shows (a tie broken another way), the label is unlearnable. This
measures how often PIBT's action equals the shortest-path move along PIBT's own episodes, for
both tie-breaks of :mod:`experts.pibt` (``rotation``: the rotation rank everywhere, the rule
before issue 11; ``path``: the closer moves in action order, the default), and what the
tie-break costs or gains in PIBT's own throughput on the very same instances.

Setting: MAPD (the seeded order stream; by default, as in training, an unlimited backlog, so
every agent always has a goal and ``agree_all`` equals ``agree_goal``; ``--order-rate`` makes
agents go idle), ``stay`` collisions, 256-step episodes,
``--episodes`` instances per (map, N) from fixed keys (``jax.random.split(key(seed), E)``, each
split by :func:`env.rollout.reset_episodes` into env, tie-break and run keys, so both
tie-breaks face identical starts, order streams and tie-break permutations); default maps and
agent counts: warehouse_tiny with 8 agents, warehouse_small with 8 and 32. Each rollout is one
jitted :func:`env.rollout.make_rollout` scan over the E environments.

Reported per (map, N, tie-break):
  * ``agree_goal``: fraction of agent-steps of agents with a goal (PICKING or DROPPING) where
    PIBT's action equals ``shortest_path_action`` (NOOP for an agent on its goal);
  * ``agree_all``: the same over all agent-steps (an idle agent's shortest-path move is NOOP);
  * where the rest goes, over agent-steps with a goal: ``tie`` (the agent has two closer moves,
    the only states a tie-break decides) and ``agree_tie`` (agreement there); the disagreements
    split into PIBT taking ``other_closer`` (another closer move: under ``path`` only when the
    first one is taken by another agent), ``stay`` and ``farther`` (blocked or pushed);
  * ``goals_per_step``: goals reached (pickups + drop-offs) per step, mean over the episodes
    (as ``benchmarks/expert_throughput.py`` and POGEMA's avg_throughput);
  * ``ratio``: path / rotation goals per step, with the standard error of the mean of the
    per-episode differences (the episodes are paired: the same instance under both rules).

    python -m benchmarks.expert_agreement [--json] [--episodes 128] [--steps 256] [--seed 0]
        [--settings warehouse_tiny:8 warehouse_small:8 warehouse_small:32]
        [--order-rate 0] [--initial-orders 0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from benchmarks.machine_info import describe, machine

import numpy as np

TIEBREAKS = ("rotation", "path")
DEFAULT_SETTINGS = ("warehouse_tiny:8", "warehouse_small:8", "warehouse_small:32")


def _tiebreak_policy(num_agents: int, tiebreak: str):
    """:class:`experts.policies.PIBTPolicy` planning with the given tie-break (that class always
    uses :func:`experts.pibt.plan`'s default)."""
    import jax

    from experts import pibt
    from experts.policies import PIBTPolicy

    @dataclasses.dataclass(frozen=True)
    class TiebreakPIBT(PIBTPolicy):
        tiebreak: str = "path"

        def act(self, params, env_params, env_states, obs, state, keys, params_axis=None):
            plan = lambda p, s, e: pibt.plan(p, s, e, tiebreak=self.tiebreak)
            actions, state = jax.vmap(plan, in_axes=(params_axis, 0, 0))(env_params, env_states, state)
            return actions, state, {}

    return TiebreakPIBT(num_agents, tiebreak=tiebreak)


def run_setting(env, tiebreak: str, episodes: int, steps: int, seed: int) -> dict:
    """E PIBT episodes of ``steps`` steps on ``env`` with ``tiebreak``: agreement and throughput.

    Returns a dict with the fractions, ``goals_per_step``, per-episode goals ``[E]`` and the
    compile and run seconds.
    """
    import jax
    import jax.numpy as jnp

    from env.paths import distance_to_goal, shortest_path_action
    from env.rollout import make_rollout, reset_episodes
    from env.types import ACTION_DELTAS, NOOP

    policy = _tiebreak_policy(env.num_agents, tiebreak)
    sp = jax.vmap(shortest_path_action, in_axes=(None, 0, 0))
    dist = jax.vmap(lambda p, g, c: distance_to_goal(p, g, c), in_axes=(None, 0, 0))
    deltas = jnp.asarray(ACTION_DELTAS)

    def emit(s):
        # Counted inside the scan: [T, E] sums instead of [T, E, N] actions on the host.
        pos, goals = s.state.positions, s.state.goals
        same = s.actions == sp(env.params, pos, goals)  # [E, N]
        has_goal = goals >= 0
        here = dist(env.params, goals, pos)  # [E, N]
        around = jnp.stack([dist(env.params, goals, pos + deltas[a]) for a in range(1, 5)])  # [4, E, N]
        tie = has_goal & (jnp.sum(around < here[None], axis=0) >= 2)
        taken = dist(env.params, goals, pos + deltas[s.actions])
        differ = has_goal & ~same
        count = lambda x: jnp.sum(x, axis=1)
        return {"same_goal": count(same & has_goal), "goal": count(has_goal), "same_all": count(same),
                "tie": count(tie), "same_tie": count(tie & same),
                "other_closer": count(differ & (taken < here)), "stay": count(differ & (s.actions == NOOP)),
                "farther": count(differ & (s.actions != NOOP) & (taken >= here)),
                "blocked": jnp.sum(s.info.blocked, axis=1)}

    rollout = make_rollout(env, policy, steps, emit=emit)

    @jax.jit
    def run(params, keys):
        start, run_key = reset_episodes(env, policy, keys, params)
        final, trace = rollout(None, params, None, start, run_key)
        return final.env.goals_reached.sum(axis=1), jax.tree.map(lambda x: x.sum(axis=0), trace)

    keys = jax.random.split(jax.random.key(seed), episodes)
    t0 = time.perf_counter()
    goals, sums = jax.device_get(jax.block_until_ready(run(env.params, keys)))
    seconds = time.perf_counter() - t0  # compile + one run (the run itself is a small part)
    agent_steps = steps * env.num_agents * episodes
    with_goal = max(int(sums["goal"].sum()), 1)
    return {
        "tiebreak": tiebreak,
        "agree_goal": float(sums["same_goal"].sum() / max(sums["goal"].sum(), 1)),
        "agree_all": float(sums["same_all"].sum() / agent_steps),
        "goal_fraction": float(sums["goal"].sum() / agent_steps),
        "tie": float(sums["tie"].sum() / with_goal),
        "agree_tie": float(sums["same_tie"].sum() / max(sums["tie"].sum(), 1)),
        **{k: float(sums[k].sum() / with_goal) for k in ("other_closer", "stay", "farther")},
        "goals_per_step": float(goals.mean() / steps),
        "episode_goals": [int(g) for g in goals],
        "blocked": int(sums["blocked"].sum()),
        "seconds": seconds,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), metavar="MAP:N",
                   help="map preset and agent count pairs")
    p.add_argument("--episodes", type=int, default=128, help="instances per setting (paired across tie-breaks)")
    p.add_argument("--steps", type=int, default=256, help="steps per episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--order-rate", type=float, default=0.0, help="orders per step (0: unlimited backlog)")
    p.add_argument("--initial-orders", type=int, default=0, help="orders at step 0 (with --order-rate > 0)")
    args = p.parse_args(argv)

    from env.environment import Environment
    from env.errors import InputError
    from env.map_specs import load_map
    from env.types import EnvConfig

    stream = f"order rate {args.order_rate}, {args.initial_orders} initial" if args.order_rate else "unlimited backlog"
    result = {"machine": machine(), "setting": f"mapd, seeded order stream ({stream}), collision stay, {args.steps}-step "
              f"episodes, {args.episodes} instances per row, seed {args.seed}", "rows": []}
    t_all = time.perf_counter()
    for item in args.settings:
        map_name, _, n = item.partition(":")
        try:
            grid_map = load_map(map_name)
            n = int(n)
        except (InputError, ValueError) as e:
            print(f"expert_agreement: error: bad setting {item!r}: {e}", file=sys.stderr)
            return 2
        config = EnvConfig(num_agents=n, max_steps=args.steps, task="mapd", order_rate=args.order_rate,
                           initial_orders=args.initial_orders)
        env = Environment(grid_map, config)
        by_rule = {rule: run_setting(env, rule, args.episodes, args.steps, args.seed) for rule in TIEBREAKS}
        rot, path = (np.asarray(by_rule[r]["episode_goals"], float) for r in ("rotation", "path"))
        diff = (path - rot) / args.steps
        row = {"map": map_name, "size": f"{grid_map.height}x{grid_map.width}", "free": grid_map.num_free,
               "agents": n, "rotation": by_rule["rotation"], "path": by_rule["path"],
               "ratio": by_rule["path"]["goals_per_step"] / max(by_rule["rotation"]["goals_per_step"], 1e-12),
               "diff_per_step": float(diff.mean()),
               "diff_se": float(diff.std(ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")}
        result["rows"].append(row)
        print(f"expert_agreement: done {map_name} N={n}", file=sys.stderr, flush=True)
    result["seconds"] = time.perf_counter() - t_all
    result["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.json:
        print(json.dumps(result))
        return 0
    m = result["machine"]
    print(f"machine: {describe(m)} -> {m['load_average_end']}")
    print(f"setting: {result['setting']}; {result['seconds']:.0f} s in all (compiles included)")
    print(_HEADER)
    for row in result["rows"]:
        print(_format_row(row))
    print("disagreements, fractions of agent-steps with a goal (rotation / path):")
    print(_HEADER_SPLIT)
    for row in result["rows"]:
        print(_format_split(row))
    return 0


_HEADER = (f"{'map':<16} {'N':>3} {'with goal':>9} | {'agree goal rot':>14} {'path':>6} | {'agree all rot':>13} "
           f"{'path':>6} | {'goals/step rot':>14} {'path':>6} {'path/rot':>8} {'diff ± se':>15} {'blocked':>7}")


_HEADER_SPLIT = (f"{'map':<16} {'N':>3} {'tie':>13} {'agree on tie':>13} {'other closer':>13} {'stay':>13} "
                 f"{'farther':>13}")


def _format_split(row: dict) -> str:
    r, p = row["rotation"], row["path"]
    pair = lambda k: f"{r[k]:.3f} / {p[k]:.3f}"
    return (f"{row['map']:<16} {row['agents']:>3} {pair('tie'):>13} {pair('agree_tie'):>13} "
            f"{pair('other_closer'):>13} {pair('stay'):>13} {pair('farther'):>13}")


def _format_row(row: dict) -> str:
    r, p = row["rotation"], row["path"]
    return (f"{row['map']:<16} {row['agents']:>3} {r['goal_fraction']:>9.3f} | {r['agree_goal']:>14.3f} "
            f"{p['agree_goal']:>6.3f} | {r['agree_all']:>13.3f} {p['agree_all']:>6.3f} | "
            f"{r['goals_per_step']:>14.3f} {p['goals_per_step']:>6.3f} {row['ratio']:>8.3f} "
            f"{row['diff_per_step']:>+7.3f} ± {row['diff_se']:.3f} {r['blocked'] + p['blocked']:>7}")


if __name__ == "__main__":
    sys.exit(main())
