"""The SePar network as one ``flax.linen`` module: feature extractor + MAT encoder + decoder.

Its parameters are ``{"params": {"features": ..., "encoder": ..., "decoder": ...}}`` (the three
parts that ``separ model-info`` counts). The methods are the entry points that
:mod:`separ_jax.model.decoding` and :class:`separ_jax.model.api.SeparModel` call through
``network.apply(params, ..., method=...)``; the scan over decoding positions lives outside the
module, as a plain ``lax.scan`` whose body applies :meth:`SeparNetwork.decoder_step`.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from separ_jax.model.config import ModelConfig
from separ_jax.model.decoder import Decoder
from separ_jax.model.encoder import Encoder
from separ_jax.model.feature_extractor import FeatureExtractor
from separ_jax.model.geometry import num_window_features
from separ_jax.model.types import BlockCache, LSTMCarry


class SeparNetwork(nn.Module):
    """Feature extractor, encoder and decoder sharing one parameter tree."""

    config: ModelConfig

    def setup(self):
        self.features = FeatureExtractor(self.config)
        self.encoder = Encoder(self.config)
        self.decoder = Decoder(self.config)

    def __call__(self, obs: jax.Array, carry: LSTMCarry, reset: jax.Array,
                 agent_mask: jax.Array, tokens: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Touches every parameter (used by ``init``): -> ``(logits [B,N,A], values [B,N])``
        with the agents decoded in index order."""
        _, z = self.features(obs, carry, reset)
        rep, values = self.encoder(z, agent_mask)
        prev_rep = geo = None
        if self.config.bind:
            prev_rep = jnp.zeros_like(rep)
            geo = jnp.zeros((*tokens.shape, num_window_features(self.config.bind_window)), rep.dtype)
        return self.decoder.parallel(tokens, rep, agent_mask, prev_rep, geo), values

    def embed(self, obs: jax.Array) -> jax.Array:
        """CNN part: ``[..., NUM_CHANNELS, m, m]`` -> ``[..., F]``."""
        return self.features.embed(obs)

    def recur(self, carry: LSTMCarry, u: jax.Array, reset: jax.Array
              ) -> tuple[LSTMCarry, jax.Array]:
        """LSTM step: ``u [..., F]`` -> ``(carry, z [..., L])``."""
        return self.features.recur(carry, u, reset)

    def encode(self, z: jax.Array, agent_mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``z [B, N, L]`` -> ``(ô [B, N, d], values [B, N])``."""
        return self.encoder(z, agent_mask)

    def decoder_prepare(self, rep_pos: jax.Array) -> tuple[jax.Array, tuple[jax.Array, ...]]:
        """Per joint action, once: ``(token table [A+1, d], attn2 queries per block
        [B, N, H, dh])``."""
        return self.decoder.token_table(), self.decoder.cross_queries(rep_pos)

    def decoder_step(self, table: jax.Array, token: jax.Array, rep: jax.Array,
                     q_cross: tuple[jax.Array, ...], caches: tuple[BlockCache, ...],
                     pos: jax.Array, mask: jax.Array, prev_rep: jax.Array | None = None,
                     geo: jax.Array | None = None) -> tuple[jax.Array, tuple[BlockCache, ...]]:
        """One cached decoding position (see :meth:`Decoder.step`)."""
        return self.decoder.step(table, token, rep, q_cross, caches, pos, mask, prev_rep, geo)

    def decoder_parallel(self, tokens: jax.Array, rep_pos: jax.Array, real_pos: jax.Array,
                         prev_rep: jax.Array | None = None, geo: jax.Array | None = None
                         ) -> jax.Array:
        """Teacher-forced logits ``[B, N, A]`` (see :meth:`Decoder.parallel`)."""
        return self.decoder.parallel(tokens, rep_pos, real_pos, prev_rep, geo)
