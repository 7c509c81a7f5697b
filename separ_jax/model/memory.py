"""Analytic estimate of the memory one training iteration needs (``separ model-info``).

It counts the arrays alive at the peak of an iteration, the backward pass of one PPO minibatch
(:func:`training_memory`):

* **rollout buffer**: the ``[T, B, N]`` trajectory: bfloat16 observations
  (``NUM_CHANNELS x m x m`` per agent-step) plus :data:`TRANSITION_WORDS` per agent-step;
* **minibatch activations**: what the backward pass of ``T x (B / minibatches) x N``
  agent-steps keeps (:func:`per_agent_step_words`), with the O(N^2) attention weights;
* **parameters**: parameters, gradients and Adam's two moments (4 float32 copies);
* **runtime**: the process with jax, flax, optax and its compiled programs (:data:`RUNTIME_GB`).

The total is ``runtime + MEASURED_SLACK x (buffer + activations) + parameters``. It ignores the
expert stream of ``loss.bc_source = expert | both`` (double the buffer and the activations);
``benchmarks/train_throughput.py`` prints it beside the measured peak RSS.
"""

from __future__ import annotations

from separ_jax.model.config import ModelConfig
from separ_jax.model.geometry import num_window_features

RUNTIME_GB = 1.5
"""Resident memory of the process with its compiled programs, before any batch-sized array."""

MEASURED_SLACK = 2.25
"""Peak RSS / counted bytes of the batch-sized parts (rollout buffer + activations), fitted with
:data:`RUNTIME_GB` by least squares to ``benchmarks/train_throughput.py``'s peak RSS (tiny
model, N from 8 to 512). It absorbs XLA's temporaries (gathered minibatch copies, the shield's
gathers, fused intermediates) and allocator slack; read the estimate as +-30% (CPU; a GPU's
allocator differs)."""

TRANSITION_WORDS = 18
"""Four-byte words per agent-step of a stored transition besides the observation: 16 per-agent
fields (actions, labels, log-probs, values, rewards, positions, order, flags) and the
advantages / targets."""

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
    """float32 words of minibatch activations per agent-step with ``agents`` agents.

    The float32 input and output of every convolution and pooling of the feature extractor
    (only the input with ``remat``, :func:`cnn_activation_words`), the FC and LSTM
    activations, :data:`PER_TOKEN_WORDS` ``x d`` for the encoder and for each of the two
    teacher-forced decoder passes (PPO's actions, BC's labels), and the attention weights,
    ``heads x N`` per attention.
    """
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
