"""Observation feature extractor (SPEC §5, paper §"Observation Feature Extractor").

Per agent, independently (weights shared by all agents)::

    o [C, m, m] -> VGG block (3× conv3x3+ReLU, maxpool 2x2) -> VGG block (same)
                 -> conv (kernel = remaining side, VALID) + ReLU            -> x0 [F]
    x1 = FC(F) -> ReLU -> FC(F)                                            -> x1 [F]
    u  = ReLU(x0 + x1)              (the paper's "x0 and x1 are summed"; PRIMAL2's residual)
    (h_t, c_t) = LSTM(u, (h_{t-1}, c_{t-1}))                               -> z_t = h_t [L]

``C = NUM_CHANNELS`` planes (3 with ``observation="follower"``). The last conv's kernel is the side
left after the two floor-mode pools (``fov // 4``), so x0 is a vector for every odd ``fov >= 5``.
The CNN part (:meth:`FeatureExtractor.embed`) is stateless, so a trajectory's ``[T, B, N]``
observations go through it as one batch; only the LSTM (:meth:`FeatureExtractor.recur`) runs
step by step.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from separ_jax.model.config import ModelConfig
from separ_jax.model.layers import RELU_GAIN, Conv, dense, orthogonal
from separ_jax.model.types import LSTMCarry


class FeatureExtractor(nn.Module):
    """CNN + LSTM observation encoder shared by all agents."""

    config: ModelConfig

    def setup(self):
        cfg = self.config
        c1, c2 = cfg.conv_channels

        def conv(ch: int, k: int, padding: str, name: str) -> Conv:
            return Conv(ch, k, padding=padding, kernel_init=orthogonal(RELU_GAIN),
                              bias_init=nn.initializers.zeros, name=name)

        self.block1 = [conv(c1, 3, "SAME", f"vgg1_conv{i}") for i in range(3)]
        self.block2 = [conv(c2, 3, "SAME", f"vgg2_conv{i}") for i in range(3)]
        self.final_conv = conv(cfg.feature_dim, cfg.pooled_size, "VALID", "final_conv")
        self.fc1 = dense(cfg.feature_dim, RELU_GAIN, name="fc1")
        self.fc2 = dense(cfg.feature_dim, 1.0, name="fc2")
        self.lstm = nn.OptimizedLSTMCell(cfg.lstm_dim, name="lstm")

    def embed(self, obs: jax.Array) -> jax.Array:
        """The stateless CNN + FC part.

        Args:
          obs: ``[..., NUM_CHANNELS, m, m]`` observations, any float or integer dtype (cast to float32
            as-is: no rescaling, so a uint8 observation must already hold the plane values);
            with ``config.observation = "follower"`` only planes 0, 3 and 6 are read.
        Returns:
          ``[..., F]`` float32 LSTM input ``ReLU(x0 + x1)``.
        Raises:
          ValueError: ``obs.shape[-3:]`` is not ``(obs_channels, fov, fov)``.
        """
        cfg = self.config
        expect = (cfg.obs_channels, cfg.fov, cfg.fov)
        if obs.shape[-3:] != expect:
            raise ValueError(f"observation shape {obs.shape}: expected [..., {expect}] "
                             f"(channels, fov, fov) for this model config")
        lead = obs.shape[:-3]
        x = obs.reshape((-1, *expect))
        if cfg.observation != "full":  # e.g. Follower's planes only (ModelConfig.observation)
            x = x[:, jnp.asarray(cfg.input_planes)]
        x = jnp.transpose(x.astype(jnp.float32), (0, 2, 3, 1))  # channels-last for nn.Conv
        for block in (self.block1, self.block2):
            for layer in block:
                x = nn.relu(layer(x))
            x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")  # floor, like PyTorch
        x0 = nn.relu(self.final_conv(x)).reshape((x.shape[0], cfg.feature_dim))
        x1 = self.fc2(nn.relu(self.fc1(x0)))
        return nn.relu(x0 + x1).reshape((*lead, cfg.feature_dim))

    def recur(self, carry: LSTMCarry, u: jax.Array, reset: jax.Array
              ) -> tuple[LSTMCarry, jax.Array]:
        """One LSTM step for every agent.

        Args:
          carry: per-agent ``h, c`` of shape ``[..., L]`` from the previous step.
          u: ``[..., F]`` output of :meth:`embed`.
          reset: ``[...]`` bool; True where this step starts a new episode: that agent's carry is
            zeroed *before* the step, so nothing leaks across episode boundaries.
        Returns:
          ``(new_carry, z)`` with ``z = h_t`` of shape ``[..., L]``.
        """
        keep = jnp.logical_not(reset)[..., None]
        c = jnp.where(keep, carry.c, 0.0)
        h = jnp.where(keep, carry.h, 0.0)
        (c, h), z = self.lstm((c, h), u)
        return LSTMCarry(h=h, c=c), z

    def __call__(self, obs: jax.Array, carry: LSTMCarry, reset: jax.Array
                 ) -> tuple[LSTMCarry, jax.Array]:
        """One step: ``obs [..., NUM_CHANNELS, m, m]`` -> ``(new_carry, z [..., L])`` (see :meth:`recur`)."""
        return self.recur(carry, self.embed(obs), reset)
