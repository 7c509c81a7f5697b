"""Parameter counts and analytic FLOPs of the SePar network.

FLOPs are counted per agent per environment step, analytically from the config:

* only multiply-accumulates of convolutions, dense layers and attention matmuls count, at
  2 FLOPs each; biases, activations, LayerNorm, softmax, pooling, the LSTM gates' elementwise
  math and sampling are left out (each O(width));
* a 3×3 'SAME' conv on an s×s map costs ``2·s²·9·C_in·C_out``: the full window at every output
  cell, zero-padding taps included, as dense conv kernels execute them (XLA's
  ``cost_analysis`` skips those taps); the last conv covers the ``fov//4`` square, one cell out;
* a query over K keys costs ``2·K·d`` (scores) + ``2·K·d`` (weighted values). Encoder queries
  read all N agents; a decoder query at position k reads k+1, so the *model* count uses the
  average (N+1)/2;
* the decoder's token embedding is a lookup of a precomputed ``[A+1, d]`` table (0 per agent).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from separ_jax.model.config import ModelConfig


@dataclasses.dataclass(frozen=True)
class FlopsBreakdown:
    """FLOPs per agent per step (see the module docstring for what is counted)."""

    num_agents: int  # N used for the attention terms
    features: int  # CNN + FC + LSTM (independent of N)
    encoder: int  # obs embedding, N-agent self-attention blocks, value head
    decoder: int  # model count: causal attention over (N+1)/2 positions on average
    decoder_cached_executed: int  # what decode_cached executes (N masked cache slots)
    decoder_full_recompute_executed: int  # what decode_full_recompute executes (N passes)

    @property
    def total(self) -> int:
        """features + encoder + decoder (model counts)."""
        return self.features + self.encoder + self.decoder


def _dense(d_in: int, d_out: int) -> int:
    return 2 * d_in * d_out


def feature_flops(cfg: ModelConfig) -> int:
    """FLOPs of the feature extractor for one agent-step."""
    c1, c2 = cfg.conv_channels
    s1, s2 = cfg.fov, cfg.fov // 2
    conv3 = lambda s, cin, cout: 2 * s * s * 9 * cin * cout
    total = conv3(s1, len(cfg.input_planes), c1) + 2 * conv3(s1, c1, c1)
    total += conv3(s2, c1, c2) + 2 * conv3(s2, c2, c2)
    total += 2 * cfg.pooled_size ** 2 * c2 * cfg.feature_dim  # last conv -> 1x1
    total += 2 * _dense(cfg.feature_dim, cfg.feature_dim)  # two FC layers
    total += _dense(cfg.feature_dim + cfg.lstm_dim, 4 * cfg.lstm_dim)  # LSTM gates
    return total


def _attention(keys: float, d: int) -> float:
    return 4.0 * keys * d  # QK^T and weights·V for one query


def encoder_flops(cfg: ModelConfig, num_agents: int) -> int:
    """FLOPs of the MAT encoder per agent-step with ``num_agents`` agents."""
    d = cfg.d_model
    block = _dense(d, 3 * d) + _attention(num_agents, d) + _dense(d, d) + 2 * _dense(d, d)
    head = _dense(d, d) + _dense(d, 1)
    return int(_dense(cfg.lstm_dim, d) + cfg.n_encoder_blocks * block + head)


def _decoder(cfg: ModelConfig, keys: float) -> float:
    d = cfg.d_model
    block = (_dense(d, 3 * d) + _attention(keys, d) + _dense(d, d)  # causal self-attention
             + _dense(d, d) + _dense(d, 2 * d) + _attention(keys, d) + _dense(d, d)  # attn2
             + 2 * _dense(d, d))  # MLP
    return cfg.n_decoder_blocks * block + _dense(d, d) + _dense(d, cfg.num_actions)


def flops_per_agent_step(cfg: ModelConfig, num_agents: int) -> FlopsBreakdown:
    """Analytic FLOPs per agent-step for ``num_agents`` agents (see the module docstring).

    Besides the model counts it gives the decoder's *executed* cost of the two decoding
    implementations: the cached scan attends over all N preallocated (masked) cache slots, N
    keys instead of (N+1)/2; the full-recompute baseline runs the N-position decoder for each
    of the N agents, N times the per-joint-action decoder cost per agent.
    """
    return FlopsBreakdown(
        num_agents=num_agents,
        features=feature_flops(cfg),
        encoder=encoder_flops(cfg, num_agents),
        decoder=int(_decoder(cfg, (num_agents + 1) / 2)),
        decoder_cached_executed=int(_decoder(cfg, num_agents)),
        decoder_full_recompute_executed=int(num_agents * _decoder(cfg, (num_agents + 1) / 2)),
    )


def param_counts(params) -> dict[str, int]:
    """Parameter counts per part ``{"features", "encoder", "decoder", "total"}``.

    Works on real parameters or on ``jax.eval_shape`` output (only shapes are read).
    """
    tree = params["params"]
    count = lambda t: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(t)))
    out = {part: count(tree[part]) for part in ("features", "encoder", "decoder")}
    out["total"] = sum(out.values())
    return out


@dataclasses.dataclass(frozen=True)
class TrainingFlops:
    """FLOPs of one training iteration per agent-step of its rollout (see
    :func:`training_flops_per_agent_step`)."""

    rollout: int  # acting: features + encoder + cached decoding, plus the bootstrap encodes
    update: int  # epochs x (forward + backward) of the sequence passes
    expert_rollout: int  # the expert-driven stream's features (0 unless it is used)

    @property
    def total(self) -> int:
        return self.rollout + self.update + self.expert_rollout


BACKWARD_FACTOR = 2
"""A backward pass costs twice its forward pass (gradients w.r.t. inputs and weights: the usual
convention for matmul-dominated networks)."""


def training_flops_per_agent_step(cfg: ModelConfig, num_agents: int, rollout_steps: int, epochs: int,
                                  expert_stream: bool = False) -> TrainingFlops:
    """Executed FLOPs of one training iteration of :mod:`separ_jax.train`, per agent-step.

    Counts what the iteration runs, with the conventions of :func:`flops_per_agent_step`:

    * rollout, per agent-step: features + encoder + the cached decoder as executed (N masked
      cache slots), plus the encoder pass that bootstraps the last value, once per
      ``rollout_steps`` steps (time-limit bootstraps, run only on truncation steps, are left
      out);
    * update: every epoch runs each transition once through features + encoder and two
      teacher-forced decoder passes (the executed actions and the expert labels), each
      executed over all N positions (the causal mask does not skip work); forward + backward
      = ``1 + BACKWARD_FACTOR`` forwards;
    * ``expert_stream``: the expert-driven rollout (features only; PIBT itself has no matmuls)
      and its own sequence pass (features + encoder + one decoder) in every epoch.

    Args:
      cfg: the model; num_agents: N; rollout_steps: T; epochs: PPO epochs.
    Returns:
      :class:`TrainingFlops` (divide the per-iteration total by ``T·B·N`` to get these).
    """
    base = flops_per_agent_step(cfg, num_agents)
    dec_full = _decoder(cfg, num_agents)
    per_pass = 1 + BACKWARD_FACTOR
    rollout = base.features + base.encoder + base.decoder_cached_executed + (base.features + base.encoder) / rollout_steps
    update = epochs * per_pass * (base.features + base.encoder + 2 * dec_full)
    expert = 0
    if expert_stream:
        expert = base.features + epochs * per_pass * (base.features + base.encoder + dec_full)
    return TrainingFlops(rollout=int(rollout), update=int(update), expert_rollout=int(expert))
