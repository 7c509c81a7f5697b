"""Autoregressive decoding (acting), the teacher-forced pass (training) and the full-recompute
baseline, all over a given decoding order.

Inputs and outputs are in agent layout; inside, everything is permuted to position layout with
``order`` (``order[b, k]`` = agent decided k-th). Padded agent slots (``agent_mask`` False) are
*skipped*, so real agents get exactly what the unpadded batch gives them: a padded slot is
never an attention key, the token of a position is the action of the previous **real**
position, sampling noise is indexed by real rank (:func:`sampling_noise`), and a padded slot's
action is NOOP with log-prob, entropy and logits 0. Sampling is Gumbel-max
(``argmax(logits + Gumbel noise)``, an exact categorical sample, noise drawn before the scan);
greedy is ``argmax``.

:func:`decode_cached` (one cached scan step per position, O(N·d) attention per agent),
:func:`decode_jacobi` (fixed-point iteration of whole teacher-forced passes) and
:func:`decode_full_recompute` (the public MAT/Mava way, O(N²·d² + N³·d) per joint action, the
baseline of ``benchmarks/decode_scaling.py``) give the same actions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from separ_jax.model import geometry as geo_lib
from separ_jax.model.config import NOOP
from separ_jax.model.decoder import init_cache, step_mask
from separ_jax.model.geometry import Geometry
from separ_jax.model.network import SeparNetwork
from separ_jax.model.order import to_agents, to_positions
from separ_jax.model.types import DecodeOutput

SHIELDED_LOGIT = -1e9
"""Logit of a move the decoding shield forbids (its softmax weight underflows to exactly 0)."""


def previous_real_index(real_pos: jax.Array) -> jax.Array:
    """``[B, N]`` int32: the last real position ``j < k`` for each position k, -1 if none."""
    n = real_pos.shape[-1]
    real_idx = jnp.where(real_pos, jnp.arange(n, dtype=jnp.int32), -1)
    last_upto = lax.cummax(real_idx, axis=1)  # last real position <= k
    return jnp.concatenate([jnp.full_like(last_upto[:, :1], -1), last_upto[:, :-1]], 1)


def previous_real_tokens(actions_pos: jax.Array, real_pos: jax.Array) -> jax.Array:
    """Decoder token ids for teacher forcing.

    Args:
      actions_pos: ``[B, N]`` int actions in position layout.
      real_pos: ``[B, N]`` bool, False for padded positions.
    Returns:
      ``[B, N]`` int32: 0 (start) where no real position precedes k, else
      ``1 + actions_pos[b, j]`` for the last real position ``j < k``. Without padding this is
      MAT's shifted one-hot input.
    """
    last_before = previous_real_index(real_pos)
    prev_action = jnp.take_along_axis(actions_pos, jnp.maximum(last_before, 0), axis=1)
    return jnp.where(last_before >= 0, prev_action + 1, 0).astype(jnp.int32)


def previous_real_reps(rep_pos: jax.Array, real_pos: jax.Array) -> jax.Array:
    """``[B, N, d]``: ô of the last real position before k (zeros if none) — whose action
    token k carries (bound tokens)."""
    last_before = previous_real_index(real_pos)
    prev = jnp.take_along_axis(rep_pos, jnp.maximum(last_before, 0)[..., None], axis=1)
    return jnp.where((last_before >= 0)[..., None], prev, 0.0)


def _layout(cfg, geometry: Geometry | None, order: jax.Array, real_pos: jax.Array):
    """The grid :class:`~separ_jax.model.geometry.Layout` in position layout, or None when the
    config reads no geometry."""
    if not cfg.uses_geometry:
        return None
    if geometry is None:
        raise ValueError("this model has bind or shield on: pass geometry= (the agents' positions and the map)")
    return geo_lib.layout(to_positions(geometry.positions, order), geometry.obstacles, real_pos,
                          cfg.bind_window)


def _shielded(cfg, logits: jax.Array, allowed: jax.Array | None) -> jax.Array:
    """Masked moves get a large finite negative logit: probability exactly 0, finite log-probs."""
    if not cfg.shield:
        return logits
    return jnp.where(allowed, logits, SHIELDED_LOGIT)


def sampling_noise(key: jax.Array, real_pos: jax.Array, num_actions: int) -> jax.Array:
    """Gumbel noise ``[B, N, A]`` in position layout, indexed by real rank: the k-th real agent
    uses ``fold_in(key, k)``, so inserting padded slots does not change a real agent's noise."""
    b, n = real_pos.shape
    rank = jnp.maximum(jnp.cumsum(real_pos, axis=1, dtype=jnp.int32) - 1, 0)  # [B, N]
    by_rank = jax.vmap(
        lambda r: jax.random.gumbel(jax.random.fold_in(key, r), (b, num_actions))
    )(jnp.arange(n))  # [N (rank), B, A]
    return by_rank[rank, jnp.arange(b)[:, None]]


def _in_positions(cfg, obs_rep: jax.Array, agent_mask: jax.Array, order: jax.Array,
                  geometry: Geometry | None):
    """``(rep_pos [B, N, d], real_pos [B, N], layout or None)``: every decoder's inputs in
    position layout."""
    rep_pos, real_pos = to_positions(obs_rep, order), to_positions(agent_mask, order)
    return rep_pos, real_pos, _layout(cfg, geometry, order, real_pos)


def _decision_noise(cfg, key: jax.Array | None, real_pos: jax.Array, greedy: bool) -> jax.Array:
    """``[B, N, A]`` Gumbel noise of sampled decoding (:func:`sampling_noise`), zeros when greedy."""
    if greedy:
        return jnp.zeros((*real_pos.shape, cfg.num_actions), jnp.float32)
    return sampling_noise(key, real_pos, cfg.num_actions)


def _actions_in_positions(cfg, actions: jax.Array, order: jax.Array) -> jax.Array:
    """Agent-layout actions ``[B, N]`` -> int32 position layout, clipped to valid actions."""
    return jnp.clip(to_positions(actions, order), 0, cfg.num_actions - 1).astype(jnp.int32)


def _choose(logits: jax.Array, noise: jax.Array, real: jax.Array, greedy: bool):
    """``logits, noise [..., A]``, ``real [...]`` -> (action, log-prob, entropy), each ``[...]``."""
    logp_all = jax.nn.log_softmax(logits, axis=-1)
    action = jnp.argmax(logits if greedy else logits + noise, axis=-1).astype(jnp.int32)
    logp = jnp.take_along_axis(logp_all, action[..., None], axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)
    return (jnp.where(real, action, NOOP), jnp.where(real, logp, 0.0),
            jnp.where(real, entropy, 0.0))


def _finish(actions, logp, entropy, logits, real_pos, order) -> DecodeOutput:
    """Position-layout results ``[B, N(, A)]`` -> agent-layout :class:`DecodeOutput`."""
    logits = jnp.where(real_pos[..., None], logits, 0.0)
    return DecodeOutput(actions=to_agents(actions, order), log_probs=to_agents(logp, order),
                        entropy=to_agents(entropy, order), logits=to_agents(logits, order))


def decode_cached(network: SeparNetwork, params, obs_rep: jax.Array, agent_mask: jax.Array,
                  order: jax.Array, key: jax.Array | None, greedy: bool,
                  geometry: Geometry | None = None) -> DecodeOutput:
    """Autoregressive decoding with key/value caches, one ``lax.scan`` step per position.

    Step k projects only the new token, appends its keys/values to the per-block caches
    (self-attention and attn2) and attends over slots ``<= k`` of the ``N`` preallocated ones;
    the attn2 queries and the token table are computed once per joint action: O(N·d) attention
    per agent, O(N·d²) projections and MLPs per joint action.

    Args:
      network: the :class:`SeparNetwork` whose ``params`` these are.
      params: its variables ``{"params": ...}``.
      obs_rep: ``[B, N, d]`` refined observations ô (agent layout).
      agent_mask: ``[B, N]`` bool, False = padded slot.
      order: ``[B, N]`` int32 permutation, position -> agent.
      key: PRNG key for sampling (unused, may be None, when ``greedy``).
      greedy: Python bool (static): argmax instead of sampling.
      geometry: the agents' cells and the map (required with ``bind`` or ``shield``).
    Returns:
      :class:`DecodeOutput` in agent layout (with the shield, ``logits`` are the masked ones).
    """
    cfg = network.config
    b, n, _ = obs_rep.shape
    rep_pos, real_pos, lay = _in_positions(cfg, obs_rep, agent_mask, order, geometry)
    table, q_cross = network.apply(params, rep_pos, method=SeparNetwork.decoder_prepare)
    noise = _decision_noise(cfg, key, real_pos, greedy)

    def pos_major(x):  # scan iterates over the leading axis
        return jnp.swapaxes(x, 0, 1)

    def body(carry, xs):
        caches, token, prev_rep, claims = carry
        pos, rep_k, q_k, real_k, noise_k = xs
        geo = allowed = None
        if lay is not None:
            geo, allowed = geo_lib.step_claims(lay, claims, pos)
        logits, caches = network.apply(params, table, token, rep_k, q_k, caches, pos,
                                       step_mask(real_pos, pos),
                                       prev_rep if cfg.bind else None, geo if cfg.bind else None,
                                       method=SeparNetwork.decoder_step)
        logits = _shielded(cfg, logits, allowed)
        action, logp, entropy = _choose(logits, noise_k, real_k, greedy)
        token = jnp.where(real_k, action + 1, token)  # padded positions pass the token on
        if cfg.bind:
            prev_rep = jnp.where(real_k[:, None], rep_k, prev_rep)
        if lay is not None:
            claims = geo_lib.record(lay, claims, pos, action, real_k)
        return (caches, token, prev_rep, claims), (action, logp, entropy, logits)

    xs = (jnp.arange(n, dtype=jnp.int32), pos_major(rep_pos), tuple(map(pos_major, q_cross)),
          pos_major(real_pos), pos_major(noise))
    prev_rep0 = jnp.zeros((b, obs_rep.shape[-1]), obs_rep.dtype) if cfg.bind else None
    claims0 = None if lay is None else geo_lib.StepClaims.empty(b, n, lay.num_cells)
    carry0 = (init_cache(cfg, b, n), jnp.zeros((b,), jnp.int32), prev_rep0, claims0)
    _, ys = lax.scan(body, carry0, xs, unroll=cfg.decode_unroll)
    return _finish(*map(pos_major, ys), real_pos, order)


def decode_jacobi(network: SeparNetwork, params, obs_rep: jax.Array, agent_mask: jax.Array,
                  order: jax.Array, key: jax.Array | None, greedy: bool,
                  geometry: Geometry | None = None, guess: jax.Array | None = None
                  ) -> tuple[DecodeOutput, jax.Array, jax.Array]:
    """The autoregressive joint action of :func:`decode_cached`, found by fixed-point iteration
    of teacher-forced passes (Jacobi decoding) instead of one scan step per position.

    Every position's choice is a function of its predecessors' choices only:
    ``a_k = argmax(logits_k(a_<k) + noise_k)``, where ``logits_k(a_<k)`` is row k of the
    teacher-forced pass (:func:`decode_teacher_forced`) and the Gumbel noise is drawn as in
    :func:`decode_cached`. This triangular system has exactly one solution — the sequential
    decoding — so iterating ``a <- choose(teacher_logits(a))`` from any guess reaches it (after
    pass t the first t positions are final), and a pass that changes nothing proves the fixed
    point. Each pass is one parallel O(N² d) decoder run with no sequential dependency, so with
    a ``guess`` close to the answer (such as PIBT's plan) a few passes replace N dependent scan
    steps. After ``config.jacobi_max_passes`` passes an unsettled joint action is decoded by
    :func:`decode_cached` instead (the same answer). The result equals :func:`decode_cached`'s
    to float rounding of the logits (an argmax could only differ on an exact tie).

    Args:
      network, params, obs_rep, agent_mask, order, key, greedy, geometry: as for
        :func:`decode_cached`.
      guess: ``[B, N]`` int actions (agent layout) to start from (None: NOOP for every agent);
        only the number of passes depends on it, never the result.
    Returns:
      ``(DecodeOutput, passes, settled)``: the :class:`DecodeOutput` of :func:`decode_cached`
      (agent layout; with the shield the masked logits), the scalar int32 number of
      teacher-forced passes run (1 when the guess is the answer: it only confirms) and a scalar
      bool, False when the cap was reached and the cached scan decided.
    """
    cfg = network.config
    b, n, _ = obs_rep.shape
    rep_pos, real_pos, lay = _in_positions(cfg, obs_rep, agent_mask, order, geometry)
    noise = _decision_noise(cfg, key, real_pos, greedy)
    start = (jnp.full((b, n), NOOP, jnp.int32) if guess is None
             else _actions_in_positions(cfg, guess, order))

    def decide(actions_pos):
        logits = _teacher_logits(network, params, rep_pos, real_pos, actions_pos, lay)
        chosen = jnp.argmax(logits if greedy else logits + noise, axis=-1).astype(jnp.int32)
        return jnp.where(real_pos, chosen, NOOP), logits

    def unsettled(state):
        passes, _, _, settled = state
        return jnp.logical_not(settled) & (passes < cfg.jacobi_max_passes)

    def iterate(state):
        passes, actions_pos, _, _ = state
        chosen, logits = decide(actions_pos)
        return passes + 1, chosen, logits, jnp.all(chosen == actions_pos)

    state0 = (jnp.int32(0), jnp.where(real_pos, start, NOOP),
              jnp.zeros((b, n, cfg.num_actions), jnp.float32), jnp.bool_(False))
    passes, _, logits, settled = lax.while_loop(unsettled, iterate, state0)

    def from_fixed_point():
        # The last pass's logits were computed from the joint action it reproduced.
        action, logp, entropy = _choose(logits, noise, real_pos, greedy)
        return _finish(action, logp, entropy, logits, real_pos, order)

    def by_scan():
        return decode_cached(network, params, obs_rep, agent_mask, order, key, greedy, geometry)

    return lax.cond(settled, from_fixed_point, by_scan), passes, settled


def _teacher_logits(network, params, rep_pos, real_pos, actions_pos, lay):
    """Teacher-forced logits ``[B, N, A]`` (position layout) of a given joint action."""
    cfg = network.config
    tokens = previous_real_tokens(actions_pos, real_pos)
    geo = allowed = None
    if lay is not None:
        geo, allowed = geo_lib.parallel_claims(lay, actions_pos, real_pos)
    prev_rep = previous_real_reps(rep_pos, real_pos) if cfg.bind else None
    logits = network.apply(params, tokens, rep_pos, real_pos, prev_rep,
                           geo if cfg.bind else None, method=SeparNetwork.decoder_parallel)
    return _shielded(cfg, logits, allowed)


def decode_teacher_forced(network: SeparNetwork, params, obs_rep: jax.Array,
                          agent_mask: jax.Array, order: jax.Array, actions: jax.Array,
                          geometry: Geometry | None = None) -> DecodeOutput:
    """One parallel causal pass giving log pi of *given* actions (training / BC).

    Args:
      obs_rep: ``[B, N, d]`` ô (agent layout).
      agent_mask: ``[B, N]`` bool.
      order: ``[B, N]`` int32 permutation, the order the actions were decoded in.
      actions: ``[B, N]`` int actions (agent layout); entries of padded slots are ignored.
      geometry: as for :func:`decode_cached` (the same shield mask and window features, from
        the given actions of the predecessors).
    Returns:
      :class:`DecodeOutput` (agent layout) whose ``actions`` are the given ones (NOOP if padded)
      and whose log-probs equal :func:`decode_cached`'s for the same actions and order.
    """
    cfg = network.config
    rep_pos, real_pos, lay = _in_positions(cfg, obs_rep, agent_mask, order, geometry)
    actions_pos = _actions_in_positions(cfg, actions, order)
    logits = _teacher_logits(network, params, rep_pos, real_pos, actions_pos, lay)
    logp_all = jax.nn.log_softmax(logits, axis=-1)
    logp = jnp.take_along_axis(logp_all, actions_pos[..., None], axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1)
    return _finish(jnp.where(real_pos, actions_pos, NOOP), jnp.where(real_pos, logp, 0.0),
                   jnp.where(real_pos, entropy, 0.0), logits, real_pos, order)


def decode_full_recompute(network: SeparNetwork, params, obs_rep: jax.Array,
                          agent_mask: jax.Array, order: jax.Array, key: jax.Array | None,
                          greedy: bool, geometry: Geometry | None = None) -> DecodeOutput:
    """BASELINE, not for training: decode the way public MAT / Mava do, re-running the whole
    parallel decoder over all N positions for every agent and keeping row k.

    Same arguments, same outputs (to float tolerance) as :func:`decode_cached`; written as a
    ``lax.scan`` over positions so that it compiles once. Cost per joint action: N full decoder
    passes.
    """
    cfg = network.config
    b, n, _ = obs_rep.shape
    rep_pos, real_pos, lay = _in_positions(cfg, obs_rep, agent_mask, order, geometry)
    noise = _decision_noise(cfg, key, real_pos, greedy)

    def body(actions_pos, pos):
        # Row pos reads only positions < pos, which are decided; later entries are placeholders.
        logits_all = _teacher_logits(network, params, rep_pos, real_pos, actions_pos, lay)
        logits = lax.dynamic_index_in_dim(logits_all, pos, axis=1, keepdims=False)
        real_k = lax.dynamic_index_in_dim(real_pos, pos, axis=1, keepdims=False)
        noise_k = lax.dynamic_index_in_dim(noise, pos, axis=1, keepdims=False)
        action, logp, entropy = _choose(logits, noise_k, real_k, greedy)
        actions_pos = lax.dynamic_update_index_in_dim(actions_pos, action[:, None], pos, axis=1)
        return actions_pos, (action, logp, entropy, logits)

    _, ys = lax.scan(body, jnp.zeros((b, n), jnp.int32), jnp.arange(n, dtype=jnp.int32))
    return _finish(*(jnp.swapaxes(y, 0, 1) for y in ys), real_pos, order)
