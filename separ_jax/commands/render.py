"""``separ render``: roll out a policy on a map and write a GIF animation or a PNG picture.

The rollout is one jitted ``lax.scan`` that keeps every step's state; drawing happens on the
host afterwards (:mod:`env.render`). ``--out FILE.gif`` writes one frame per state (the initial
state and one per step) with short trails; ``--out FILE.png`` writes the final state with the
whole trajectory as trails. ``--fov M`` outlines agent 0's M×M field of view.
"""

from __future__ import annotations

import argparse
import os

from separ_jax.commands.env_args import (RENDER_STEPS_MAX, add_env_arguments, check_count, check_env_args,
                                        env_config_from_args, ranged_help)



def _policy_choices():
    """The planners of :mod:`experts.registry` and their aliases (read at each use)."""
    from experts.registry import NameView

    return NameView(aliases=True)


FORMATS = (".gif", ".png")
# Ranges (inclusive) of render's own counts; --agents/--steps/--seed are env_args.RANGES's
# (--steps at most RENDER_STEPS_MAX: every state and every frame is held in memory).
FOV_RANGE = (3, 255)
CELL_RANGE = (1, 64)
TRAIL_RANGE = (0, RENDER_STEPS_MAX)
MAX_FPS = 100.0  # GIF delays are in 1/100 s: faster cannot be shown
MAX_IMAGE_SIDE = 4096  # px: one RGB frame of 4096 x 4096 is 48 MiB


def register(subparsers) -> None:
    p = subparsers.add_parser("render", help="roll out a policy and write a GIF or PNG of it",
                              description=__doc__.split("\n\n")[0])
    add_env_arguments(p, map_default="warehouse_small", agents_default=8, steps_default=32,
                      steps_help="steps to roll out (every state and GIF frame is kept in memory)",
                      seed_help="PRNG seed of starts, goals, orders and the random actions", steps_max=RENDER_STEPS_MAX)
    p.add_argument("--policy", choices=_policy_choices(), default="random", metavar="PLANNER",
                   help="a planner of experts/registry.py: %(choices)s (expert = pibt; default: %(default)s)")
    p.add_argument("--out", required=True, metavar="FILE", help="output image: FILE.gif (animation) or FILE.png (final state)")
    p.add_argument("--fov", type=int, default=None, metavar="M",
                   help=ranged_help("outline agent 0's M x M field of view; odd", *FOV_RANGE))
    p.add_argument("--cell", type=int, default=None, metavar="PX",
                   help=ranged_help(f"pixels per cell; the image's long side is at most {MAX_IMAGE_SIDE} px", *CELL_RANGE,
                                    "about 800 px on the long side"))
    p.add_argument("--trail", type=int, default=8, metavar="STEPS",
                   help=ranged_help("GIF: trail length in steps", *TRAIL_RANGE, 8))
    p.add_argument("--fps", type=float, default=8.0,
                   help=f"GIF: frames per second (0 < FPS <= {MAX_FPS:g}; default: %(default)s)")
    p.set_defaults(run=run)


def _check_args(args: argparse.Namespace) -> str:
    """Validates the arguments that need no map; returns the output format (``.gif``/``.png``)."""
    from env.errors import InputError
    from env.observation import check_fov

    ext = os.path.splitext(args.out)[1].lower()
    if ext not in FORMATS:
        shown = repr(ext) if ext else "none"
        raise InputError(f"--out {args.out}: unknown image type {shown} (expected .gif or .png)")
    folder = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(folder):
        raise InputError(f"--out {args.out}: the folder {folder} does not exist")
    check_env_args(args)
    from experts.registry import check_task

    try:
        check_task(args.policy, args.task)
    except InputError as e:
        raise InputError(f"--policy {e}") from None
    check_count("--trail", args.trail, *TRAIL_RANGE)
    if not 0 < args.fps <= MAX_FPS:  # also rejects nan
        raise InputError(f"--fps: must be a number with 0 < FPS <= {MAX_FPS:g}, got {args.fps}")
    if args.cell is not None:
        check_count("--cell", args.cell, *CELL_RANGE, what="a number of pixels")
    if args.fov is not None:
        try:
            check_fov(args.fov)
        except InputError as e:
            raise InputError(f"--{e}") from None
        check_count("--fov", args.fov, *FOV_RANGE, what="an odd integer")
    from env.render import _pil  # fail before the rollout when pillow is missing

    _pil()
    return ext


def rollout_states(env, policy: str, steps: int, key):
    """Rolls out ``policy`` for ``steps`` steps from ``env.reset``; every state is kept.

    One episode of the rollout engine (:mod:`env.rollout`) on the instance of ``key``, the same
    instance ``separ eval`` plays for that key.

    Args:
      env: :class:`env.environment.Environment` (with distance tables where the planner needs them).
      policy: a planner of :mod:`experts.registry`; steps: T; key: PRNG key.
    Returns:
      :class:`env.types.EnvState` with a leading ``[T + 1]`` axis (initial state first).
    """
    import jax
    import jax.numpy as jnp

    from env.rollout import make_rollout, reset_episodes
    from experts.registry import make_policy

    actor = make_policy(policy, env)
    rollout = make_rollout(env, actor, steps, emit=lambda s: s.state)

    @jax.jit
    def run(params, key):
        start, run_key = reset_episodes(env, actor, key[None], params)
        final, states = rollout(None, params, None, start, run_key)
        every = jax.tree.map(lambda before, last: jnp.concatenate([before[:, 0], last], axis=0), states, final.env)
        return every

    return run(env.params, key)


def run(args: argparse.Namespace) -> int:
    ext = _check_args(args)

    import jax

    from env.errors import InputError

    from env import render
    from env.environment import Environment
    from env.map_specs import load_map

    grid_map = load_map(args.map)
    if args.cell is not None and args.cell * max(grid_map.height, grid_map.width) > MAX_IMAGE_SIDE:
        side = args.cell * max(grid_map.height, grid_map.width)
        raise InputError(f"--cell {args.cell}: the {grid_map.height} x {grid_map.width} map would be {side} px "
                         f"on its long side, at most {MAX_IMAGE_SIDE}")
    config = env_config_from_args(args)
    from experts.registry import planner_spec

    env = Environment(grid_map, config, distances=planner_spec(args.policy).needs_distances)
    states = rollout_states(env, args.policy, args.steps, jax.random.key(args.seed))
    if ext == ".gif":
        render.save_gif(env, states, args.out, cell=args.cell, trail_length=args.trail, fps=args.fps, fov=args.fov)
        frames = args.steps + 1
    else:
        render.save_png(env, states, args.out, cell=args.cell, fov=args.fov)
        frames = 1
    final = jax.tree.map(lambda x: x[-1], states)
    metrics = env.metrics(final)
    print(f"wrote {args.out}: {grid_map.name} ({grid_map.height}x{grid_map.width}), {args.agents} agents, "
          f"{args.policy} policy, task {args.task}, {args.steps} steps, {frames} frame{'s' if frames > 1 else ''}; "
          f"throughput {float(metrics['throughput']):.3f} goals/step, {int(metrics['collisions'])} blocked moves")
    return 0
