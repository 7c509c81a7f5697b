"""The SePar network's decoding: cached scan == teacher forcing, causality, order equivariance,
padding invariance, compile-once. Tiny model, fov 5, fixed shapes so each jitted function
compiles once per module. Parameters are re-drawn at O(1) scale (MAT's 0.01 gains would make
a fresh decoder almost ignore its inputs, and these tests vacuous)."""

from __future__ import annotations

import collections
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import random_params

from separ_jax.model import (
    LSTMCarry,
    NOOP,
    SeparModel,
    index_order,
    inverse_order,
    is_permutation,
    make_config,
    priority_order,
    random_order,
    to_agents,
    to_positions,
)

B, N, FOV = 2, 5, 5
MODEL = SeparModel(make_config("tiny", fov=FOV))
TOL = 1e-5
TRACES: collections.Counter = collections.Counter()


def counted(name: str, fn):
    """``fn`` that counts its traces per (input shapes/dtypes, keyword arguments)."""
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        shapes = tuple((x.shape, str(x.dtype)) for x in jax.tree_util.tree_leaves(args))
        TRACES[(name, shapes, tuple(sorted(kwargs.items())))] += 1
        return fn(*args, **kwargs)
    return wrapped


# One jitted function per entry point, shared by all tests (compile time is the test budget);
# the compile-once test reads TRACES after the others have called them with many inputs.
ACT = jax.jit(counted("act", MODEL.act), static_argnames="greedy")
EVALUATE = jax.jit(counted("evaluate", MODEL.evaluate))


@jax.jit
def all_decoders(params, obs_rep, mask, order, key):
    """Cached scan (sampling), teacher forcing on its actions, and the full-recompute baseline."""
    cached = MODEL.decode(params, obs_rep, mask, order, key)
    tf = MODEL.decode_teacher_forced(params, obs_rep, mask, order, cached.actions)
    full = MODEL.decode_full_recompute(params, obs_rep, mask, order, key)
    return cached, tf, full


PARAM_SHAPES = jax.eval_shape(MODEL.init, jax.random.PRNGKey(0))


def random_inputs(seed: int, n: int = N, pad: bool = True):
    """(params, obs, carry, reset, agent_mask, order, key) for one example, drawn in numpy."""
    rng = np.random.default_rng(seed)
    params = random_params(PARAM_SHAPES, rng)
    obs = (rng.random((B, n, 13, FOV, FOV)) < 0.3).astype(np.float32)
    lstm = MODEL.config.lstm_dim
    carry = LSTMCarry(h=jnp.asarray(rng.standard_normal((B, n, lstm)), jnp.float32),
                      c=jnp.asarray(rng.standard_normal((B, n, lstm)), jnp.float32))
    reset = rng.random((B, n)) < 0.3
    mask = rng.random((B, n)) < 0.7 if pad else np.ones((B, n), bool)
    mask[:, 0] = True
    order = np.stack([rng.permutation(n) for _ in range(B)]).astype(np.int32)
    key = jax.random.PRNGKey(seed)
    return (params, jnp.asarray(obs), carry, jnp.asarray(reset), jnp.asarray(mask),
            jnp.asarray(order), key)


def close(a, b, tol=TOL):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=tol, rtol=0)


# ------------------------------------------------------------------ (a) cached == teacher forced
@settings(max_examples=8, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**30), greedy=st.booleans())
def test_cached_decoding_matches_teacher_forced(seed, greedy):
    params, obs, carry, reset, mask, order, key = random_inputs(seed)
    out = ACT(params, obs, carry, reset, mask, order, key, greedy=greedy)
    ev = EVALUATE(params, obs, carry, reset, mask, order, out.actions)
    close(ev.log_probs, out.log_probs)
    close(ev.entropy, out.entropy)
    close(ev.values, out.values)
    close(ev.carry.h, out.carry.h)
    # the decoders themselves agree on every logit, and with the full-recompute baseline
    rep = jnp.asarray(np.random.default_rng(seed).standard_normal((B, N, MODEL.config.d_model)),
                      jnp.float32)
    cached, tf, full = all_decoders(params, rep, mask, order, key)
    close(cached.logits, tf.logits)
    close(cached.log_probs, tf.log_probs)
    np.testing.assert_array_equal(np.asarray(full.actions), np.asarray(cached.actions))
    close(full.log_probs, cached.log_probs)
    if greedy:
        np.testing.assert_array_equal(
            np.asarray(out.actions),
            np.where(np.asarray(mask), np.argmax(np.asarray(ev.logits), -1), NOOP))


def test_sampling_covers_actions_and_depends_on_key():
    params, obs, carry, reset, mask, order, _ = random_inputs(3, pad=False)
    acts = np.stack([np.asarray(ACT(params, obs, carry, reset, mask, order,
                                    jax.random.PRNGKey(s)).actions) for s in range(12)])
    assert len(np.unique(acts)) > 1  # different keys give different joint actions
    assert acts.min() >= 0 and acts.max() <= 4


# --------------------------------------------------------------------------------- (b) causality
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_causality_action_at_k_changes_no_logit_at_or_before_k(seed):
    params, obs, carry, reset, _, order, key = random_inputs(seed, pad=False)
    mask = jnp.ones((B, N), bool)
    actions = jnp.asarray(np.random.default_rng(seed).integers(0, 5, (B, N)), jnp.int32)
    base = EVALUATE(params, obs, carry, reset, mask, order, actions)
    base_pos = np.asarray(to_positions(base.logits, order))
    for k in range(N):
        agent = order[:, k]
        changed = actions.at[jnp.arange(B), agent].set((actions[jnp.arange(B), agent] + 1) % 5)
        pert = EVALUATE(params, obs, carry, reset, mask, order, changed)
        pert_pos = np.asarray(to_positions(pert.logits, order))
        np.testing.assert_array_equal(pert_pos[:, : k + 1], base_pos[:, : k + 1])
        if k < N - 1:  # ... and the decoder does read the predecessors' actions
            assert np.abs(pert_pos[:, k + 1:] - base_pos[:, k + 1:]).max() > 1e-4
    # the values (encoder) never depend on the actions
    close(pert.values, base.values, 0)


# ------------------------------------------------------------------ (c) order equivariance
@pytest.mark.parametrize("seed,greedy", [(0, False), (1, False), (2, True)])
def test_order_equivariance(seed, greedy):
    """Decoding with order sigma == decoding the physically permuted agents in index order."""
    params, obs, carry, reset, mask, order, key = random_inputs(seed)
    out = ACT(params, obs, carry, reset, mask, order, key, greedy=greedy)
    perm = lambda x: to_positions(x, order)  # agent order[b, k] becomes agent k
    out_p = ACT(params, perm(obs), jax.tree_util.tree_map(perm, carry), perm(reset), perm(mask),
                index_order(B, N), key, greedy=greedy)
    np.testing.assert_array_equal(np.asarray(perm(out.actions)), np.asarray(out_p.actions))
    close(perm(out.log_probs), out_p.log_probs)
    close(perm(out.values), out_p.values)
    close(perm(out.entropy), out_p.entropy)


# ---------------------------------------------------------------------- (d) padding invariance
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_padded_agents_change_nothing_for_real_agents(seed):
    n_real, n_pad = 3, 5
    rng = np.random.default_rng(seed)
    params, obs_r, carry_r, reset_r, _, _, key = random_inputs(seed, n=n_real, pad=False)
    mask_r = jnp.ones((B, n_real), bool)
    order_r = jnp.asarray(np.stack([rng.permutation(n_real) for _ in range(B)]), jnp.int32)
    # Padded layout: real agents at random slots, garbage elsewhere, padded slots anywhere in order.
    slots = np.stack([np.sort(rng.choice(n_pad, n_real, replace=False)) for _ in range(B)])
    bi = np.arange(B)[:, None]
    scatter = lambda x, fill: jnp.asarray(fill).at[bi, slots].set(x)
    obs_p = scatter(obs_r, 5.0 * rng.standard_normal((B, n_pad, 13, FOV, FOV), np.float32))
    carry_p = jax.tree_util.tree_map(
        lambda x: scatter(x, rng.standard_normal((B, n_pad, x.shape[-1]), np.float32)), carry_r)
    reset_p = scatter(reset_r, rng.random((B, n_pad)) < 0.5)
    mask_p = scatter(mask_r, np.zeros((B, n_pad), bool))
    order_p = np.zeros((B, n_pad), np.int32)
    for b in range(B):
        pads = [i for i in range(n_pad) if i not in slots[b]]
        seq = [int(slots[b][a]) for a in np.asarray(order_r[b])]
        for p in pads:  # insert each padded slot at a random place in the order
            seq.insert(int(rng.integers(0, len(seq) + 1)), p)
        order_p[b] = seq
    assert is_permutation(order_p)
    order_p = jnp.asarray(order_p)

    out_r = ACT(params, obs_r, carry_r, reset_r, mask_r, order_r, key)
    out_p = ACT(params, obs_p, carry_p, reset_p, mask_p, order_p, key)
    gather = lambda x: np.asarray(x)[bi, slots]
    np.testing.assert_array_equal(gather(out_p.actions), np.asarray(out_r.actions))
    for field in ("log_probs", "values", "entropy"):
        close(gather(getattr(out_p, field)), getattr(out_r, field))
    pad = ~np.asarray(mask_p)
    assert np.all(np.asarray(out_p.actions)[pad] == NOOP)
    for field in ("log_probs", "values", "entropy"):
        assert np.all(np.asarray(getattr(out_p, field))[pad] == 0.0)
    # the training pass too, with junk actions in the padded slots
    acts_p = jnp.where(mask_p, out_p.actions, 3)
    ev_r = EVALUATE(params, obs_r, carry_r, reset_r, mask_r, order_r, out_r.actions)
    ev_p = EVALUATE(params, obs_p, carry_p, reset_p, mask_p, order_p, acts_p)
    close(gather(ev_p.log_probs), ev_r.log_probs)
    close(gather(ev_p.logits), ev_r.logits)
    close(ev_p.log_probs, out_p.log_probs)


# ------------------------------------------------------------------------- (e) compile once
def test_act_and_evaluate_compile_once_per_shape():
    for seed in range(3):  # new params, observations, masks, orders, keys: same shapes
        params, obs, carry, reset, mask, order, key = random_inputs(100 + seed)
        for greedy in (False, True):
            out = ACT(params, obs, carry, reset, mask, order, key, greedy=greedy)
            EVALUATE(params, obs, carry, reset, mask, order, out.actions)
    assert {name for name, *_ in TRACES} == {"act", "evaluate"}
    # every (shapes, greedy) signature seen in this module was traced exactly once
    assert max(TRACES.values()) == 1, TRACES


# ------------------------------------------------------------------------------ other pieces
def test_outputs_are_in_agent_layout():
    """Agent i's log-prob is where its action is: recomputing per agent from position logits."""
    params, obs, carry, reset, mask, order, key = random_inputs(5)
    out = ACT(params, obs, carry, reset, mask, order, key)
    ev = EVALUATE(params, obs, carry, reset, mask, order, out.actions)
    logp = jax.nn.log_softmax(ev.logits)
    mine = jnp.take_along_axis(logp, out.actions[..., None], -1)[..., 0]
    close(jnp.where(mask, mine, 0.0), out.log_probs)


def test_evaluate_sequence_matches_stepwise_evaluate():
    t = 3
    params, obs0, carry, _, mask, _, _ = random_inputs(11)
    rng = np.random.default_rng(11)
    obs = jnp.asarray(rng.random((t, *obs0.shape)) < 0.3, jnp.float32)
    reset = jnp.asarray(rng.random((t, B, N)) < 0.3)
    orders = jnp.asarray(np.stack([[rng.permutation(N) for _ in range(B)] for _ in range(t)]),
                         jnp.int32)
    actions = jnp.asarray(rng.integers(0, 5, (t, B, N)), jnp.int32)
    seq = jax.jit(MODEL.evaluate_sequence)(params, obs, carry, reset, mask, orders, actions)
    c = carry
    for i in range(t):
        ev = EVALUATE(params, obs[i], c, reset[i], mask, orders[i], actions[i])
        close(seq.log_probs[i], ev.log_probs)
        close(seq.values[i], ev.values)
        c = ev.carry
    close(seq.carry.h, c.h)


def test_order_helpers():
    key = jax.random.PRNGKey(0)
    order = random_order(key, 4, 9)
    assert is_permutation(order) and not is_permutation(jnp.zeros((1, 3), jnp.int32))
    assert not np.array_equal(np.asarray(order[0]), np.asarray(order[1]))
    inv = inverse_order(order)
    np.testing.assert_array_equal(np.asarray(jnp.take_along_axis(order, inv, 1)),
                                  np.asarray(index_order(4, 9)))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((4, 9, 3)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(to_agents(to_positions(x, order), order)),
                                  np.asarray(x))
    pri = jnp.array([[1.0, 3.0, 3.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(priority_order(pri)), [[1, 2, 0, 3]])
