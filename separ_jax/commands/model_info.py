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
    # No model import here: ``separ --help`` must not pay for importing jax.
    p = subparsers.add_parser("model-info",
                              help="print parameter counts and FLOPs of a model preset",
                              description=__doc__.split("\n\n")[0])
    preset = p.add_argument("--preset", default="paper", help="model preset: %(presets)s (default: %(default)s)")
    preset.presets = LazyChoices(_preset_names)  # read when the help is formatted (the model imports jax)
    p.add_argument("--fov", type=int, default=None, metavar="M",
                   help=ranged_help("field of view m, odd", *FOV_RANGE, "the preset's"))
    p.add_argument("--agents", type=int, default=64, metavar="N",
                   help=ranged_help("agents N used for the attention FLOPs", *RANGES["agents"], 64))
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def model_info(preset: str, fov: int | None, agents: int) -> dict:
    """The report as a dict (raises :class:`env.errors.InputError` on bad input)."""
    import dataclasses

    import jax

    from env.errors import InputError
    from separ_jax.model import SeparModel, flops_per_agent_step, make_config, param_counts

    check_count("--agents", agents, *RANGES["agents"])
    if fov is not None and not fov % 2:
        raise InputError(f"--fov: must be an odd integer in {FOV_RANGE[0]}..{FOV_RANGE[1]}, got {fov}")
    if fov is not None:
        check_count("--fov", fov, *FOV_RANGE, what="an odd integer")
    cfg = make_config(preset) if fov is None else make_config(preset, fov=fov)
    model = SeparModel(cfg)
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    params = param_counts(shapes)
    flops = flops_per_agent_step(cfg, agents)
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
    }


def _fmt(x: int) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(x) >= div:
            return f"{x / div:.2f}{unit}"
    return str(x)


def run(args: argparse.Namespace) -> int:
    info = model_info(args.preset, args.fov, args.agents)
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
    return 0
