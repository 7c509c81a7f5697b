"""Decoding orders and the position <-> agent layout maps.

An order is ``order: [B, N] int32``, a permutation of ``0..N-1`` per environment: ``order[b, k]``
is the agent decided at position k. It must be a permutation (not checked under jit; use
:func:`is_permutation` in host code). Padded agent slots may sit anywhere in it: the decoder
skips them (see :mod:`separ_jax.model.decoding`), so the helpers below need not move them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def index_order(batch: int, num_agents: int) -> jax.Array:
    """``[B, N]`` the identity order (agent 0 first)."""
    return jnp.broadcast_to(jnp.arange(num_agents, dtype=jnp.int32), (batch, num_agents))


def random_order(key: jax.Array, batch: int, num_agents: int) -> jax.Array:
    """``[B, N]`` an independent uniformly random permutation per environment (draw a fresh key
    every step for the paper's ``random`` order)."""
    keys = jax.random.split(key, batch)
    perm = jax.vmap(lambda k: jax.random.permutation(k, num_agents))(keys)
    return perm.astype(jnp.int32)


def priority_order(priority: jax.Array) -> jax.Array:
    """``priority [B, N]`` (higher = earlier; e.g. PIBT's priorities) -> ``[B, N]`` order.

    Ties go to the lower agent index (stable sort), so the result is deterministic.
    """
    return jnp.argsort(-priority, axis=-1, stable=True).astype(jnp.int32)


def inverse_order(order: jax.Array) -> jax.Array:
    """``[B, N]`` position of each agent: ``inv[b, order[b, k]] = k``."""
    b, n = order.shape
    pos = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (b, n))
    return jnp.zeros_like(order).at[jnp.arange(b)[:, None], order].set(pos)


def to_positions(x: jax.Array, order: jax.Array) -> jax.Array:
    """Agent layout ``[B, N, ...]`` -> position layout: ``out[b, k] = x[b, order[b, k]]``."""
    idx = order.reshape(order.shape + (1,) * (x.ndim - 2))
    return jnp.take_along_axis(x, idx, axis=1)


def to_agents(x_pos: jax.Array, order: jax.Array) -> jax.Array:
    """Position layout ``[B, N, ...]`` -> agent layout: ``out[b, order[b, k]] = x_pos[b, k]``."""
    return to_positions(x_pos, inverse_order(order))


def is_permutation(order) -> bool:
    """Host-side check that every row of ``order [B, N]`` is a permutation of ``0..N-1``."""
    order = np.asarray(order)
    return bool(np.all(np.sort(order, axis=-1) == np.arange(order.shape[-1])))
