"""Jacobi decoding (``ModelConfig.decoding = "jacobi"``): fixed-point iteration of teacher-forced
passes gives the joint action of the cached autoregressive scan, settling within N + 1 passes,
and hands over to the scan (same answer) when ``jacobi_max_passes`` is reached first.

Tiny models at fov 5 with O(1)-scale random parameters (tests/model_helpers.random_params), so
that every agent's choice really depends on its predecessors' and the iteration is not trivially
settled after one pass; the instances are test_coordination's random rooms (padding included).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from model_helpers import random_params
from test_coordination import BOUND, PARAMS, PLAIN, SHIELDED, B, N, random_instance

from separ_jax.model import SeparModel
from separ_jax.model.decoding import decode_cached, decode_jacobi
from separ_jax.model.geometry import Geometry

MODELS = {"plain": PLAIN, "bound": BOUND, "shielded": SHIELDED}


def _decoders(model):
    def run(params, rep, mask, order, key, geometry, guess, greedy):
        cached = decode_cached(model.network, params, rep, mask, order, key, greedy, geometry)
        net = model.network
        return (cached, decode_jacobi(net, params, rep, mask, order, key, greedy, geometry),
                decode_jacobi(net, params, rep, mask, order, key, greedy, geometry, guess),
                decode_jacobi(net, params, rep, mask, order, key, greedy, geometry, cached.actions))

    return jax.jit(run, static_argnames="greedy")


# Uncapped (N + 1 passes always settle) and capped at 2 passes (the scan finishes most cases).
UNCAPPED = {name: _decoders(SeparModel(m.config.replace(jacobi_max_passes=N + 1)))
            for name, m in MODELS.items()}
CAPPED = _decoders(SeparModel(SHIELDED.config.replace(jacobi_max_passes=2)))


def _inputs(name, seed, pad):
    rng = np.random.default_rng(seed + 11)
    params = random_params(PARAMS[name], rng)
    obstacles, positions, mask, order = random_instance(seed, 0.25, pad)
    rep = jnp.asarray(rng.standard_normal((B, N, 32)), jnp.float32)
    geometry = Geometry(positions=jnp.asarray(positions), obstacles=jnp.asarray(obstacles))
    guess = jnp.asarray(rng.integers(0, 5, (B, N)), jnp.int32)
    return params, rep, jnp.asarray(mask), jnp.asarray(order), jax.random.PRNGKey(seed), geometry, guess


@settings(max_examples=12, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**30), greedy=st.booleans(), pad=st.booleans(),
       name=st.sampled_from(sorted(MODELS)))
def test_jacobi_decoding_equals_the_cached_scan_from_any_guess(seed, greedy, pad, name):
    params, rep, mask, order, key, geometry, guess = _inputs(name, seed, pad)
    geo = None if name == "plain" else geometry
    cached, *runs = UNCAPPED[name](params, rep, mask, order, key, geo, guess, greedy=greedy)
    for out, passes, settled in runs:
        _assert_same(out, cached)
        # After pass t the first t positions are final: settled within N + 1 passes.
        assert bool(settled) and 1 <= int(passes) <= N + 1
    assert int(runs[2][1]) == 1  # the guess was the answer: one pass only confirms it


def _assert_same(out, cached):
    np.testing.assert_array_equal(np.asarray(out.actions), np.asarray(cached.actions))
    np.testing.assert_allclose(np.asarray(out.log_probs), np.asarray(cached.log_probs), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.entropy), np.asarray(cached.entropy), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.logits), np.asarray(cached.logits), atol=1e-4)


def test_capped_jacobi_hands_unsettled_actions_to_the_scan():
    """At the pass cap an unsettled joint action is decoded by the scan: the same answer, and
    ``settled`` says which way it went (both ways occur on these instances)."""
    ways = set()
    for seed in range(6):
        params, rep, mask, order, key, geometry, guess = _inputs("shielded", seed, seed % 2 == 0)
        cached, *runs = CAPPED(params, rep, mask, order, key, geometry, guess, greedy=bool(seed % 3))
        for out, passes, settled in runs:
            _assert_same(out, cached)
            assert int(passes) <= 2
            ways.add(bool(settled))
    assert ways == {True, False}


def test_jacobi_needs_more_than_one_pass_when_predecessors_matter():
    """Not vacuous: from NOOP the O(1)-scale network changes some decision after the first pass
    on at least one of these instances (so the fixed point is really iterated to)."""
    most = 0
    for seed in range(4):
        params, rep, mask, order, key, geometry, guess = _inputs("shielded", seed, False)
        _, (_, passes, _), _, _ = UNCAPPED["shielded"](params, rep, mask, order, key, geometry,
                                                       guess, greedy=False)
        most = max(most, int(passes))
    assert most >= 3


def test_model_act_with_jacobi_decoding_equals_the_scan():
    """``SeparModel.act`` under ``decoding = "jacobi"`` (encoder included, a guess passed) gives
    the scan model's actions, log-probs and values for the same parameters and key."""
    jacobi = SeparModel(SHIELDED.config.replace(decoding="jacobi"))
    rng = np.random.default_rng(5)
    params = random_params(PARAMS["shielded"], rng)
    obstacles, positions, mask, order = random_instance(5, 0.25, False)
    geometry = Geometry(positions=jnp.asarray(positions), obstacles=jnp.asarray(obstacles))
    obs = jnp.asarray(rng.random((B, N, 13, 5, 5)) < 0.3, jnp.float32)
    carry = SHIELDED.initial_carry(B, N)
    reset = jnp.ones((B, N), bool)
    key = jax.random.PRNGKey(9)
    guess = jnp.zeros((B, N), jnp.int32)

    def act(model):
        return jax.jit(lambda p: model.act(p, obs, carry, reset, None, jnp.asarray(order), key,
                                           geometry=geometry, guess=guess))(params)

    scan, jac = act(SHIELDED), act(jacobi)
    np.testing.assert_array_equal(np.asarray(jac.actions), np.asarray(scan.actions))
    np.testing.assert_allclose(np.asarray(jac.log_probs), np.asarray(scan.log_probs), atol=1e-5)
    np.testing.assert_allclose(np.asarray(jac.values), np.asarray(scan.values), atol=1e-6)
