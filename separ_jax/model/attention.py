"""Multi-head attention as used by MAT, split so the decoder can cache keys and values.

:func:`masked_attention` serves every all-positions pass (encoder, teacher-forced decoder);
:func:`cached_attention` is the same computation for one query position against a key/value
cache (autoregressive decoding); both use the same mask, scaling and softmax, so their log-probs
agree to float rounding. Masked scores are replaced (``where``, not added) by a large negative
finite number: a masked key gets weight exactly 0, and a query with *no* valid key (only a
padded agent's) gets a finite uniform average instead of NaN.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from separ_jax.model.layers import SMALL_GAIN, dense

_MASKED = -1e30


def masked_attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array) -> jax.Array:
    """Scaled dot-product attention.

    Args:
      q: ``[B, Tq, H, dh]`` queries.
      k: ``[B, Tk, H, dh]`` keys.
      v: ``[B, Tk, H, dh]`` values.
      mask: ``[B, Tq, Tk]`` bool, True = the query may read that key.
    Returns:
      ``[B, Tq, H, dh]``.
    """
    scores = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(q.shape[-1])
    scores = jnp.where(mask[:, None], scores, _MASKED)
    weights = jax.nn.softmax(scores, axis=-1)
    return jnp.einsum("bhqk,bkhd->bqhd", weights, v)


def cache_groups(batch: int, n_heads: int, head_dim: int) -> int:
    """Leading size of a decoder cache: ``B*H``, or ``2`` when ``B*H == 1`` and ``dh`` is even.

    With a single (batch, head) group XLA:CPU rewrites the cache dots as slow elementwise loop
    fusions; splitting the head's width into two halves keeps them batched dots (scores are the
    sum of the halves' scores).
    """
    g = batch * n_heads
    return 2 if g == 1 and head_dim % 2 == 0 else g


def cached_attention(q: jax.Array, k_new: jax.Array, v_new: jax.Array, k_cache: jax.Array,
                     v_cache: jax.Array, pos: jax.Array, mask: jax.Array
                     ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One query position against a key/value cache: write slot ``pos``, then attend.

    Equal (to rounding) to row ``pos`` of :func:`masked_attention`. The caches are
    ``[G, N, dh*B*H/G]`` with ``G = cache_groups(B, H, dh)`` (the layout the batched dot reads
    without a reshape), and the new entry is written *before* the cache is read: together they
    let XLA update the loop-carried cache in place (otherwise XLA:CPU copies it every step).

    Args:
      q, k_new, v_new: ``[B, H, dh]`` query, key and value of position ``pos``.
      k_cache, v_cache: ``[G, N, w]`` (see above); slots ``< pos`` hold earlier positions.
      pos: scalar int32.
      mask: ``[B, N]`` bool, readable slots (``j <= pos`` and real).
    Returns:
      ``(out [B, H, dh], k_cache, v_cache)`` with slot ``pos`` written.
    """
    b, h, dh = q.shape
    g, n, w = k_cache.shape
    split = g // (b * h)  # 1, or 2 when one (batch, head) group is cut into two halves
    k_cache = lax.dynamic_update_slice_in_dim(k_cache, k_new.reshape(g, 1, w), pos, axis=1)
    v_cache = lax.dynamic_update_slice_in_dim(v_cache, v_new.reshape(g, 1, w), pos, axis=1)
    scores = jnp.einsum("gd,gnd->gn", q.reshape(g, w), k_cache)
    scores = scores.reshape(b * h, split, n).sum(axis=1) / math.sqrt(dh)
    mask = jnp.broadcast_to(mask[:, None], (b, h, n)).reshape(b * h, n)
    weights = jax.nn.softmax(jnp.where(mask, scores, _MASKED), axis=-1)
    weights = jnp.broadcast_to(weights[:, None], (b * h, split, n)).reshape(g, n)
    out = jnp.einsum("gn,gnd->gd", weights, v_cache)
    return out.reshape(b, h, dh), k_cache, v_cache


def split_heads(x: jax.Array, n_heads: int) -> jax.Array:
    """``[..., T, d]`` -> ``[..., T, H, d/H]``."""
    return x.reshape((*x.shape[:-1], n_heads, x.shape[-1] // n_heads))


def merge_heads(x: jax.Array) -> jax.Array:
    """``[..., T, H, dh]`` -> ``[..., T, H*dh]``."""
    return x.reshape((*x.shape[:-2], x.shape[-2] * x.shape[-1]))


class SelfAttention(nn.Module):
    """MAT self-attention with a fused q/k/v projection (3 orthogonal blocks, gain 0.01)."""

    d_model: int
    n_heads: int

    def setup(self):
        self.qkv = dense(3 * self.d_model, SMALL_GAIN, name="qkv", parts=3)
        self.out = dense(self.d_model, SMALL_GAIN, name="out")

    def project(self, x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``x [B, T, d]`` -> ``q, k, v``, each ``[B, T, H, dh]``."""
        q, k, v = jnp.split(self.qkv(x), 3, axis=-1)
        return tuple(split_heads(t, self.n_heads) for t in (q, k, v))

    def output(self, heads: jax.Array) -> jax.Array:
        """Attention result ``[B, T, H, dh]`` -> ``[B, T, d]`` through the output projection."""
        return self.out(merge_heads(heads))

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        """``x [B, T, d]``, ``mask [B, T, T]`` -> ``[B, T, d]``."""
        q, k, v = self.project(x)
        return self.output(masked_attention(q, k, v, mask))


class CrossAttention(nn.Module):
    """Attention with queries from one stream and keys/values from another.

    In MAT's decoder (attn2) the *queries* come from the refined observations ô of the agent being
    decided and the keys/values from the causally masked action stream; :meth:`query` is
    therefore computed once per joint action and :meth:`key_value` once per decoded position.
    """

    d_model: int
    n_heads: int

    def setup(self):
        self.q = dense(self.d_model, SMALL_GAIN, name="q")
        self.kv = dense(2 * self.d_model, SMALL_GAIN, name="kv", parts=2)
        self.out = dense(self.d_model, SMALL_GAIN, name="out")

    def query(self, x: jax.Array) -> jax.Array:
        """``[B, T, d]`` -> ``[B, T, H, dh]``."""
        return split_heads(self.q(x), self.n_heads)

    def key_value(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``[B, T, d]`` -> ``k, v``, each ``[B, T, H, dh]``."""
        k, v = jnp.split(self.kv(x), 2, axis=-1)
        return split_heads(k, self.n_heads), split_heads(v, self.n_heads)

    def output(self, heads: jax.Array) -> jax.Array:
        """``[B, T, H, dh]`` -> ``[B, T, d]``."""
        return self.out(merge_heads(heads))
