"""Analytic estimate of the memory one training iteration needs (``separ model-info``).

The estimate counts the arrays that are alive at the peak of an iteration, which is the
backward pass of one PPO minibatch:

* **rollout buffer** — the whole ``[T, B, N]`` trajectory the update reads: observations
  (bfloat16, ``13 x m x m`` per agent-step) plus the per-agent fields of a transition (actions,
  labels, log-probs, values, rewards, positions, order, flags: 16 four-byte words) and the
  advantages / targets (2 words);
* **minibatch activations** — what the backward pass of one minibatch of
  ``T x (B / minibatches) x N`` agent-steps keeps from its forward pass: the float32 input and
  output of every convolution and pooling of the feature extractor (only the float32 input
  with ``model.remat``, which recomputes the rest in the backward pass), the FC and LSTM
  activations, and the transformer's activations — ``per_token_words x d`` per agent-step for
  the encoder and for each of the two teacher-forced decoder passes (PPO's actions and BC's
  labels), plus the attention weights, ``heads x N`` per agent-step for each attention of the
  encoder and the decoder passes (this is the O(N^2) term);
* **parameters** — parameters, gradients and Adam's two moments (4 copies, float32);
* **runtime** — the Python process with jax, flax and optax imported and its compiled
  programs (``RUNTIME_GB``).

The total is ``runtime + MEASURED_SLACK x (buffer + activations) + parameters``: the counted
bytes times the measured ratio of peak RSS to them (see :data:`MEASURED_SLACK`).

``benchmarks/train_throughput.py`` prints the estimate beside the measured peak RSS of each
row. The counting ignores XLA's temporary
buffers of fused ops and allocator fragmentation (which :data:`MEASURED_SLACK` absorbs) and the
expert stream of ``loss.bc_source = expert | both`` (double the rollout buffer and the
activations).
"""

from __future__ import annotations

from separ_jax.model.config import ModelConfig
from separ_jax.model.geometry import num_window_features

RUNTIME_GB = 1.5
"""Resident memory of the process with its compiled programs, before any batch-sized array."""

MEASURED_SLACK = 2.25
"""Measured peak RSS / counted bytes of the batch-sized parts (rollout buffer + activations).

Calibrated on ``benchmarks/train_throughput.py`` (tiny, the demo's 8 envs x 32 steps,
benchmarks/RESULTS.md "Speed and memory, part 4"): peak RSS 1.34 / 2.77 / 6.11 GB at N = 8 / 64
/ 256 (2 minibatches) and 4.38 GB at N = 512 (``model.remat``, 8 minibatches) against 0.06 /
0.47 / 2.14 / 1.07 GB counted; the least-squares line is ``RSS = 1.56 GB + 2.24 x counted``,
rounded here to ``1.5 + 2.25 x``: +26% / -5% / +4% / -10% on those four runs. The factor is
XLA's temporaries (the update's gathered minibatch copies, the shield's ``[B, N, A, 4]``
gathers, fused intermediates) and allocator slack that the counting leaves out; read the
estimate as +-30% (CPU; a GPU's allocator differs)."""

TRANSITION_WORDS = 18
"""Four-byte words per agent-step of a stored transition besides the observation."""

PER_TOKEN_WORDS = 12
"""float32 activations per agent and model width kept by one transformer pass (LayerNorms,
q/k/v, attention output, MLP hidden and output, residuals)."""


def cnn_activation_words(cfg: ModelConfig, remat: bool) -> int:
    """float32 words per observation the feature extractor's backward pass keeps."""
    m = cfg.fov
    c1, c2 = cfg.conv_channels
    p1, p2 = m // 2, cfg.pooled_size
    obs = cfg.obs_channels * m * m
    if remat:
        return obs
    # Inputs of the six 3x3 convs, outputs (pre/post ReLU) of each, pool inputs/outputs, last conv.
    inputs = obs + 2 * c1 * m * m + c1 * p1 * p1 + 2 * c2 * p1 * p1 + c2 * p2 * p2
    outputs = 3 * c1 * m * m + 3 * c2 * p1 * p1 + c1 * p1 * p1 + c2 * p2 * p2 + cfg.feature_dim
    return inputs + outputs


def per_agent_step_words(cfg: ModelConfig, agents: int, remat: bool) -> int:
    """float32 words of minibatch activations per agent-step (see the module docstring)."""
    f, lstm, d, h = cfg.feature_dim, cfg.lstm_dim, cfg.d_model, cfg.n_heads
    features = cnn_activation_words(cfg, remat) + 4 * f + 10 * lstm
    encoder = PER_TOKEN_WORDS * d * cfg.n_encoder_blocks + 3 * d + h * agents * cfg.n_encoder_blocks
    decoder_pass = (PER_TOKEN_WORDS * 2 * d + 2 * h * agents) * cfg.n_decoder_blocks + 4 * d
    if cfg.bind:
        decoder_pass += num_window_features(cfg.bind_window) + 3 * d
    return features + encoder + 2 * decoder_pass


def training_memory(cfg: ModelConfig, agents: int, num_envs: int, rollout_steps: int,
                    minibatches: int, remat: bool = False, num_params: int | None = None) -> dict:
    """Estimated peak memory of one training iteration, in GB (1e9 bytes), by part.

    Args:
      cfg: the network's :class:`ModelConfig`.
      agents: N; num_envs: B; rollout_steps: T; minibatches: PPO minibatches (over envs).
      remat: the feature extractor is rematerialised in the backward pass (``model.remat``).
      num_params: parameter count (default: computed from ``cfg`` with ``jax.eval_shape``).
    Returns:
      ``{"train_memory_gb", "rollout_buffer_gb", "minibatch_activations_gb", "parameters_gb",
      "runtime_gb", "slack", "agent_steps", "minibatch_agent_steps"}`` (the parts are the counted
      bytes, the total includes :data:`MEASURED_SLACK`).
    """
    if num_params is None:
        import jax

        from separ_jax.model.api import SeparModel
        from separ_jax.model.flops import param_counts

        shapes = jax.eval_shape(SeparModel(cfg).init, jax.random.PRNGKey(0))
        num_params = param_counts(shapes)["total"]
    steps = agents * num_envs * rollout_steps
    mb_steps = steps // max(minibatches, 1)
    obs_bytes = cfg.obs_channels * cfg.fov * cfg.fov * 2  # bfloat16
    buffer = steps * (obs_bytes + 4 * TRANSITION_WORDS)
    activations = mb_steps * 4 * per_agent_step_words(cfg, agents, remat)
    params = 4 * 4 * num_params
    parts = {
        "rollout_buffer_gb": buffer / 1e9,
        "minibatch_activations_gb": activations / 1e9,
        "parameters_gb": params / 1e9,
        "runtime_gb": RUNTIME_GB,
    }
    total = RUNTIME_GB + MEASURED_SLACK * (buffer + activations) / 1e9 + params / 1e9
    return {"train_memory_gb": total, **parts, "slack": MEASURED_SLACK, "agent_steps": steps,
            "minibatch_agent_steps": mb_steps}
