"""MAT decoder: the autoregressive policy over agents in decoding order.

Inputs are in *position* layout (position k = the k-th agent of the decoding order). Token k
embeds the action chosen at the previous real position (a start token first,
:meth:`Decoder.token_table`); :class:`DecodeBlock` s refine it against ô of the agent being
decided; a head ``Dense -> GELU -> LN -> Dense(A)`` with a small orthogonal gain gives the
logits. :meth:`Decoder.parallel` runs all positions at once under the causal mask (training,
teacher forcing); :meth:`Decoder.step` runs one position against key/value caches (acting).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from separ_jax.model.attention import (
    CrossAttention,
    SelfAttention,
    cache_groups,
    cached_attention,
    masked_attention,
)
from separ_jax.model.config import ModelConfig
from separ_jax.model.layers import RELU_GAIN, Head, ResidualMLP, dense
from separ_jax.model.types import BlockCache


def causal_mask(real_pos: jax.Array) -> jax.Array:
    """``real_pos [B, N]`` bool -> ``[B, N, N]``: query k reads key j iff j <= k and j is real."""
    n = real_pos.shape[-1]
    causal = jnp.arange(n)[None, :] <= jnp.arange(n)[:, None]
    return causal[None] & real_pos[:, None, :]


def step_mask(real_pos: jax.Array, pos: jax.Array) -> jax.Array:
    """Row ``pos`` of :func:`causal_mask`: ``[B, N]`` (cache slots j <= pos that are real)."""
    return (jnp.arange(real_pos.shape[-1])[None, :] <= pos) & real_pos


def init_cache(config: ModelConfig, batch: int, n: int) -> tuple[BlockCache, ...]:
    """Zeroed caches, one :class:`BlockCache` per decoder block, each ``[G, N, B*H*dh/G]`` with
    ``G = cache_groups(B, H, dh)`` (``[B*H, N, dh]`` unless B*H == 1)."""
    g = cache_groups(batch, config.n_heads, config.head_dim)
    zeros = jnp.zeros((g, n, batch * config.d_model // g), jnp.float32)
    return tuple(BlockCache(zeros, zeros, zeros, zeros) for _ in range(config.n_decoder_blocks))


class DecodeBlock(nn.Module):
    """One MAT decoder block (MAT's ``DecodeBlock``), in parallel or one position at a time::

        x = LN1(x + SelfAttn_causal(x))                 # what the predecessors did
        x = LN2(ô_k + Attn(q = ô_k, k = v = x, causal))  # MAT's attn2: ô as the query
        x = LN3(x + MLP(x))

    As in MAT (and Mava) attn2 takes its *query* from ô of the agent being decided: the decoder
    has no positional encoding, so this is what tells position k *which* agent it decides for.
    Both attentions are causal and both have a key/value cache.
    """

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.self_attn = SelfAttention(cfg.d_model, cfg.n_heads)
        self.cross_attn = CrossAttention(cfg.d_model, cfg.n_heads)
        self.ln1 = nn.LayerNorm()
        self.ln2 = nn.LayerNorm()
        self.ln3 = nn.LayerNorm()
        self.mlp = ResidualMLP(cfg.d_model)

    def cross_query(self, rep: jax.Array) -> jax.Array:
        """``ô [B, N, d]`` (position layout) -> attn2 queries ``[B, N, H, dh]``."""
        return self.cross_attn.query(rep)

    def parallel(self, x: jax.Array, rep: jax.Array, q_cross: jax.Array, mask: jax.Array
                 ) -> jax.Array:
        """All positions: ``x, rep [B, N, d]``, ``q_cross [B, N, H, dh]``, ``mask [B, N, N]``."""
        q, k, v = self.self_attn.project(x)
        x = self.ln1(x + self.self_attn.output(masked_attention(q, k, v, mask)))
        ck, cv = self.cross_attn.key_value(x)
        x = self.ln2(rep + self.cross_attn.output(masked_attention(q_cross, ck, cv, mask)))
        return self.ln3(x + self.mlp(x))

    def step(self, x: jax.Array, rep: jax.Array, q_cross: jax.Array, cache: BlockCache,
             pos: jax.Array, mask: jax.Array) -> tuple[jax.Array, BlockCache]:
        """Position ``pos`` only.

        Args:
          x, rep: ``[B, d]`` block input at ``pos`` and ô of the agent at ``pos``.
          q_cross: ``[B, H, dh]`` its precomputed attn2 query.
          cache: this block's caches, slots ``< pos`` filled by earlier positions; slot ``pos``
            is written here.
          pos: scalar int32 position.
          mask: ``[B, N]`` readable slots (:func:`step_mask`).
        Returns:
          ``(x [B, d], updated cache)``.
        """
        q, k, v = (t[:, 0] for t in self.self_attn.project(x[:, None]))
        att, self_k, self_v = cached_attention(q, k, v, cache.self_k, cache.self_v, pos, mask)
        x = self.ln1(x + self.self_attn.output(att[:, None])[:, 0])
        ck, cv = (t[:, 0] for t in self.cross_attn.key_value(x[:, None]))
        att, cross_k, cross_v = cached_attention(q_cross, ck, cv, cache.cross_k, cache.cross_v,
                                                 pos, mask)
        x = self.ln2(rep + self.cross_attn.output(att[:, None])[:, 0])
        x = self.ln3(x + self.mlp(x))
        return x, BlockCache(self_k=self_k, self_v=self_v, cross_k=cross_k, cross_v=cross_v)


class Decoder(nn.Module):
    """Token table, decoder blocks and policy head.

    With ``config.bind`` (bound predecessor tokens, :mod:`separ_jax.model.geometry`) the token
    of position k also carries *who* took the previous action,
    ``LN(GELU(Dense(onehot) + Dense_id(ô_j)))`` with j the previous real position (ô 0 for the
    start token), and before the head ``x += MLP(window features)``: the cells around the
    deciding agent that its predecessors claimed and their actions. Otherwise plain MAT.
    """

    config: ModelConfig

    def setup(self):
        cfg = self.config
        self.action_embed = dense(cfg.d_model, RELU_GAIN, use_bias=False)
        self.ln = nn.LayerNorm()
        self.blocks = [DecodeBlock(cfg) for _ in range(cfg.n_decoder_blocks)]
        self.head = Head(cfg.d_model, cfg.num_actions, cfg.policy_head_gain)
        if cfg.bind:
            self.identity = dense(cfg.d_model, RELU_GAIN, use_bias=False)
            self.geometry_mlp = ResidualMLP(cfg.d_model)

    def token_table(self) -> jax.Array:
        """``[A+1, d]`` per token id (0 = start, a+1 = previous action a): the block-0 input
        ``LN(GELU(Dense(onehot)))`` (plain MAT; it depends on the id alone, so it is evaluated
        once and looked up), or its pre-activation ``Dense(onehot)`` (``bind``)."""
        onehot = jnp.eye(self.config.num_actions + 1, dtype=jnp.float32)
        if self.config.bind:
            return self.action_embed(onehot)
        return self.ln(nn.gelu(self.action_embed(onehot)))

    def token_inputs(self, table: jax.Array, tokens: jax.Array, prev_rep: jax.Array | None
                     ) -> jax.Array:
        """Block-0 inputs ``[..., d]`` of token ids ``[...]``; ``prev_rep [..., d]`` is ô of the
        position that took the token's action (zeros for the start token; ``bind`` only)."""
        if not self.config.bind:
            return table[tokens]
        return self.ln(nn.gelu(table[tokens] + self.identity(prev_rep)))

    def _head(self, x: jax.Array, geo: jax.Array | None) -> jax.Array:
        if self.config.bind:
            x = x + self.geometry_mlp(geo)
        return self.head(x)

    def cross_queries(self, rep_pos: jax.Array) -> tuple[jax.Array, ...]:
        """``ô [B, N, d]`` (position layout) -> per block attn2 queries ``[B, N, H, dh]``."""
        return tuple(block.cross_query(rep_pos) for block in self.blocks)

    def parallel(self, tokens: jax.Array, rep_pos: jax.Array, real_pos: jax.Array,
                 prev_rep: jax.Array | None = None, geo: jax.Array | None = None) -> jax.Array:
        """Teacher-forced pass over all positions.

        Args:
          tokens: ``[B, N]`` int32 token ids (0 start, a+1 previous real position's action a).
          rep_pos: ``[B, N, d]`` ô in position layout.
          real_pos: ``[B, N]`` bool, False for padded positions (masked out as keys).
          prev_rep: ``[B, N, d]`` ô of the position each token's action belongs to (``bind``).
          geo: ``[B, N, F]`` window features of each position (``bind``; see
            :func:`separ_jax.model.geometry.parallel_claims`).
        Returns:
          ``[B, N, A]`` logits in position layout; row k depends only on positions ``< k``'s
          decisions and on its own ô.
        """
        x = self.token_inputs(self.token_table(), tokens, prev_rep)
        mask = causal_mask(real_pos)
        for block, q in zip(self.blocks, self.cross_queries(rep_pos)):
            x = block.parallel(x, rep_pos, q, mask)
        return self._head(x, geo)

    def step(self, table: jax.Array, token: jax.Array, rep: jax.Array,
             q_cross: tuple[jax.Array, ...], caches: tuple[BlockCache, ...], pos: jax.Array,
             mask: jax.Array, prev_rep: jax.Array | None = None, geo: jax.Array | None = None
             ) -> tuple[jax.Array, tuple[BlockCache, ...]]:
        """One decoding position against the caches.

        Args:
          table: ``[A+1, d]`` from :meth:`token_table` (computed once per joint action).
          token: ``[B]`` int32 token id at ``pos``.
          rep: ``[B, d]`` ô of the agent at ``pos``.
          q_cross: per block ``[B, H, dh]`` attn2 query of that agent (precomputed).
          caches: per block :class:`BlockCache`.
          pos: scalar int32.
          mask: ``[B, N]`` readable slots (:func:`step_mask`).
          prev_rep: ``[B, d]`` ô of the position that took the token's action (``bind``).
          geo: ``[B, F]`` this position's window features (``bind``).
        Returns:
          ``(logits [B, A], updated caches)``.
        """
        x = self.token_inputs(table, token, prev_rep)
        new_caches = []
        for block, q, cache in zip(self.blocks, q_cross, caches):
            x, cache = block.step(x, rep, q, cache, pos, mask)
            new_caches.append(cache)
        return self._head(x, geo), tuple(new_caches)
