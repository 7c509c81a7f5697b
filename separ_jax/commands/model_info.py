"""``separ model-info``: parameter counts and FLOPs per agent-step of a model preset.

Parameters are counted from the shapes of a freshly initialised network (``jax.eval_shape``: no
compute). FLOPs are analytic (:mod:`separ_jax.model.flops`): 2 per multiply-accumulate of convs,
dense layers and attention matmuls; the attention terms use the agent count given by ``--agents``.
"""

from __future__ import annotations

import argparse
import json

from separ_jax.commands.env_args import RANGES, LazyChoices, check_count, ranged_help

FOV_RANGE = (5, 255)  # odd; two 2x2 max-pools need >= 5


def _preset_names():
    from separ_jax.model.config import PRESETS

    return tuple(PRESETS)


def register(subparsers) -> None:
    """Adds ``model-info`` and its arguments (no model import: ``separ --help`` stays jax-free)."""
    p = subparsers.add_parser("model-info",
                              help="print parameter counts and FLOPs of a model preset",
                              description=__doc__.split("\n\n")[0])
    preset = p.add_argument("--preset", default="paper", help="model preset: %(presets)s (default: %(default)s)")
    preset.presets = LazyChoices(_preset_names)  # read when the help is formatted (the model imports jax)
    p.add_argument("--fov", type=int, default=None, metavar="M",
                   help=ranged_help("field of view m, odd", *FOV_RANGE, "the preset's"))
    p.add_argument("--agents", type=int, default=64, metavar="N",
                   help=ranged_help("agents N used for the attention FLOPs", *RANGES["agents"], 64))
    p.add_argument("--batch", type=int, default=8, metavar="B",
                   help=ranged_help("parallel environments B of the training-memory estimate", *RANGES["batch"], 8))
    p.add_argument("--steps", type=int, default=32, metavar="T",
                   help=ranged_help("rollout steps T per iteration of the training-memory estimate",
                                    *RANGES["steps"], 32))
    p.add_argument("--minibatches", type=int, default=2, metavar="K",
                   help="PPO minibatches (over environments; must divide B; default: 2)")
    p.add_argument("--remat", action="store_true",
                   help="estimate with the CNN rematerialised in the backward pass (model.remat)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def model_info(preset: str, fov: int | None, agents: int, batch: int = 8, steps: int = 32,
               minibatches: int = 2, remat: bool = False) -> dict:
    """The report as a dict (raises :class:`env.errors.InputError` on bad input).

    ``train_memory_gb`` (and its parts under ``train_memory``) is the estimated peak memory of
    one training iteration with N = ``agents``, B = ``batch`` environments, T = ``steps`` rollout
    steps and ``minibatches`` PPO minibatches (:func:`separ_jax.model.memory.training_memory`).
    """
    import dataclasses

    import jax

    from env.errors import InputError
    from separ_jax.model import SeparModel, flops_per_agent_step, make_config, param_counts
    from separ_jax.model.memory import training_memory

    check_count("--agents", agents, *RANGES["agents"])
    check_count("--batch", batch, *RANGES["batch"])
    check_count("--steps", steps, *RANGES["steps"])
    check_count("--minibatches", minibatches, 1, batch)
    if batch % minibatches:
        raise InputError(f"--minibatches {minibatches}: must divide --batch {batch}")
    if fov is not None and not fov % 2:
        raise InputError(f"--fov: must be an odd integer in {FOV_RANGE[0]}..{FOV_RANGE[1]}, got {fov}")
    if fov is not None:
        check_count("--fov", fov, *FOV_RANGE, what="an odd integer")
    cfg = make_config(preset) if fov is None else make_config(preset, fov=fov)
    model = SeparModel(cfg)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    params = param_counts(shapes)
    flops = flops_per_agent_step(cfg, agents)
    memory = training_memory(cfg, agents=agents, num_envs=batch, rollout_steps=steps,
                             minibatches=minibatches, remat=remat, num_params=params["total"])
    return {
        "preset": preset,
        "config": dataclasses.asdict(cfg),
        "params": params,
        "flops_per_agent_step": {
            "n_agents": agents,
            "features": flops.features,
            "encoder": flops.encoder,
            "decoder": flops.decoder,
            "total": flops.total,
            "decoder_cached_executed": flops.decoder_cached_executed,
            "decoder_full_recompute_executed": flops.decoder_full_recompute_executed,
        },
        "train_memory_gb": memory["train_memory_gb"],
        "train_memory": {"agents": agents, "batch": batch, "steps": steps, "minibatches": minibatches,
                         "remat": remat, **memory},
    }


def _fmt(x: int) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= div:
            return f"{x / div:.2f}{unit}"
    return str(x)


def run(args: argparse.Namespace) -> int:
    """Prints :func:`model_info` of the arguments as text or JSON; returns 0."""
    info = model_info(args.preset, args.fov, args.agents, args.batch, args.steps, args.minibatches,
                      args.remat)
    if args.json:
        print(json.dumps(info))
        return 0
    cfg, params, fl = info["config"], info["params"], info["flops_per_agent_step"]
    print(f"model preset {info['preset']}: fov {cfg['fov']}, conv {tuple(cfg['conv_channels'])}, "
          f"feature {cfg['feature_dim']}, lstm {cfg['lstm_dim']}, d_model {cfg['d_model']}, "
          f"heads {cfg['n_heads']}, blocks {cfg['n_encoder_blocks']}+{cfg['n_decoder_blocks']}")
    print(f"{'part':<20}{'params':>12}{'FLOPs/agent-step':>20}")
    for part in ("features", "encoder", "decoder", "total"):
        print(f"{part:<20}{params[part]:>12,}{_fmt(fl[part]):>20}")
    print(f"attention FLOPs use N = {fl['n_agents']} agents (encoder: N keys per query; decoder: "
          f"causal, (N+1)/2 keys on average)")
    print(f"decoder as executed per agent-step: KV-cached scan "
          f"{_fmt(fl['decoder_cached_executed'])} (N masked cache slots), full recompute "
          f"{_fmt(fl['decoder_full_recompute_executed'])} (N decoder passes per joint action)")
    mem = info["train_memory"]
    print(f"training memory (estimate) at N = {mem['agents']}, B = {mem['batch']}, T = {mem['steps']}, "
          f"{mem['minibatches']} minibatches{', CNN rematerialised' if mem['remat'] else ''}: "
          f"{mem['train_memory_gb']:.2f} GB = runtime {mem['runtime_gb']:.1f} + {mem['slack']:.1f} x counted "
          f"(rollout buffer {mem['rollout_buffer_gb']:.2f} + minibatch activations "
          f"{mem['minibatch_activations_gb']:.2f}) + parameters and Adam {mem['parameters_gb']:.3f}")
    return 0
