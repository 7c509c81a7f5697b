"""The SePar observation feature extractor: shapes, input dtypes, per-agent independence, LSTM
carry reset, and the [T, B, N] sequence path. Tiny model, fov 5."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from separ_jax.model import LSTMCarry, SeparModel, make_config

B, N, T, FOV = 2, 3, 3, 5
MODEL = SeparModel(make_config("tiny", fov=FOV))
PARAMS = MODEL.init(jax.random.PRNGKey(0))
FEATURES = jax.jit(MODEL.features)
L = MODEL.config.lstm_dim


def binary_obs(seed: int, shape=(B, N)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((*shape, 13, FOV, FOV)) < 0.3).astype(np.float32)


def random_carry(seed: int) -> LSTMCarry:
    rng = np.random.default_rng(seed)
    return LSTMCarry(h=jnp.asarray(rng.standard_normal((B, N, L)), jnp.float32),
                     c=jnp.asarray(rng.standard_normal((B, N, L)), jnp.float32))


def test_shapes_and_input_dtypes():
    obs = binary_obs(0)
    zero = MODEL.initial_carry(B, N)
    reset = jnp.zeros((B, N), bool)
    ref = FEATURES(PARAMS, jnp.asarray(obs), zero, reset)
    assert ref.z.shape == (B, N, L) and ref.z.dtype == jnp.float32
    assert ref.carry.h.shape == ref.carry.c.shape == (B, N, L)
    np.testing.assert_array_equal(np.asarray(ref.z), np.asarray(ref.carry.h))  # z_t = h_t
    for dtype in (jnp.uint8, jnp.bfloat16):  # cast to float32 inside: same values, same z
        out = FEATURES(PARAMS, jnp.asarray(obs, dtype), zero, reset)
        assert out.z.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(out.z), np.asarray(ref.z), atol=1e-6)


def test_agents_are_processed_independently():
    obs = binary_obs(1)
    zero = MODEL.initial_carry(B, N)
    reset = jnp.zeros((B, N), bool)
    base = np.asarray(FEATURES(PARAMS, jnp.asarray(obs), zero, reset).z)
    obs2 = obs.copy()
    obs2[1, 2] = 1.0 - obs2[1, 2]
    moved = np.asarray(FEATURES(PARAMS, jnp.asarray(obs2), zero, reset).z)
    changed = np.abs(moved - base).max(-1) > 0
    assert changed[1, 2] and changed.sum() == 1


def test_reset_zeroes_the_carry_before_the_step():
    obs = jnp.asarray(binary_obs(2))
    carry = random_carry(3)
    zero = MODEL.initial_carry(B, N)
    none = jnp.zeros((B, N), bool)
    fresh = FEATURES(PARAMS, obs, zero, none)
    all_reset = FEATURES(PARAMS, obs, carry, ~none)
    np.testing.assert_array_equal(np.asarray(all_reset.z), np.asarray(fresh.z))
    np.testing.assert_array_equal(np.asarray(all_reset.carry.c), np.asarray(fresh.carry.c))
    kept = FEATURES(PARAMS, obs, carry, none)
    assert np.abs(np.asarray(kept.z) - np.asarray(fresh.z)).min(-1).max() > 0  # memory matters
    mixed = jnp.asarray([[True, False, True], [False, False, True]])
    part = np.asarray(FEATURES(PARAMS, obs, carry, mixed).z)
    m = np.asarray(mixed)
    np.testing.assert_array_equal(part[m], np.asarray(fresh.z)[m])
    np.testing.assert_array_equal(part[~m], np.asarray(kept.z)[~m])


def test_features_sequence_equals_stepwise_scan():
    rng = np.random.default_rng(4)
    obs = jnp.asarray(binary_obs(5, (T, B, N)))
    reset = jnp.asarray(rng.random((T, B, N)) < 0.3)
    carry0 = random_carry(6)
    seq = jax.jit(MODEL.features_sequence)(PARAMS, obs, carry0, reset)
    assert seq.z.shape == (T, B, N, L)
    c = carry0
    for t in range(T):
        step = FEATURES(PARAMS, obs[t], c, reset[t])
        np.testing.assert_allclose(np.asarray(seq.z[t]), np.asarray(step.z), atol=1e-6)
        c = step.carry
    np.testing.assert_allclose(np.asarray(seq.carry.c), np.asarray(c.c), atol=1e-6)


def test_wrong_observation_shape_is_rejected():
    with pytest.raises(ValueError, match="expected"):
        MODEL.features(PARAMS, jnp.zeros((B, N, 13, 7, 7)), MODEL.initial_carry(B, N),
                       jnp.zeros((B, N), bool))


@pytest.mark.parametrize("fov", [5, 7, 9, 11, 13])
def test_every_odd_fov_gives_a_vector_x0(fov):
    model = SeparModel(make_config("tiny", fov=fov))
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    kernel = shapes["params"]["features"]["final_conv"]["kernel"].shape
    assert kernel[:2] == ((fov // 2) // 2,) * 2  # the last conv covers the pooled map
    out = jax.eval_shape(model.features, shapes, jnp.zeros((1, 2, 13, fov, fov), jnp.uint8),
                         model.initial_carry(1, 2), jnp.zeros((1, 2), bool))
    assert out.z.shape == (1, 2, model.config.lstm_dim)


@pytest.mark.parametrize("padding,k,hw,c_in,c_out", [
    ("SAME", 3, 7, 13, 8), ("SAME", 3, 5, 8, 16), ("SAME", 2, 6, 3, 4),
    ("VALID", 2, 2, 16, 32), ("VALID", 3, 7, 4, 5),
])
def test_conv_layer_equals_flax_conv_forward_and_gradients(padding, k, hw, c_in, c_out):
    """``layers.Conv`` (:func:`layers.conv2d`: the banded matmul on CPU) is ``nn.Conv``: same parameters,
    same outputs, same gradients for the kernel, the bias and the input."""
    import flax.linen as nn

    from separ_jax.model.layers import Conv

    x = jax.random.normal(jax.random.PRNGKey(hw), (3, hw, hw, c_in))
    ours, ref = Conv(c_out, k, padding=padding), nn.Conv(c_out, (k, k), padding=padding)
    params = ref.init(jax.random.PRNGKey(1), x)
    assert jax.tree.map(jnp.shape, ours.init(jax.random.PRNGKey(1), x)) == jax.tree.map(jnp.shape, params)
    np.testing.assert_allclose(ours.apply(params, x), ref.apply(params, x), rtol=1e-5, atol=1e-5)
    loss = lambda m: (lambda p, x: jnp.sum(jnp.sin(m.apply(p, x))))
    got = jax.grad(loss(ours), argnums=(0, 1))(params, x)
    want = jax.grad(loss(ref), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("impl", ["banded_conv2d", "xla_conv2d"])
@pytest.mark.parametrize("padding,k,hw,c_in,c_out", [
    ("SAME", 3, 11, 13, 8), ("SAME", 3, 5, 8, 16), ("SAME", 2, 6, 3, 4), ("VALID", 3, 7, 4, 5),
])
def test_both_convolutions_equal_xla_convolution_and_its_autodiff(impl, padding, k, hw, c_in, c_out):
    """Both ways :func:`layers.conv2d` may compute a convolution (the banded matmul on CPU, XLA's
    convolution with the custom backward elsewhere) give ``lax.conv``'s outputs and autodiff
    gradients, also inside a ``lax.scan`` (where the update runs them)."""
    from separ_jax.model import layers

    conv = getattr(layers, impl)
    x = jax.random.normal(jax.random.PRNGKey(hw), (4, hw, hw, c_in))
    w = jax.random.normal(jax.random.PRNGKey(k), (k, k, c_in, c_out)) * 0.3
    ref = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), padding,
                                                    dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(conv(x, w, padding), ref(x, w), rtol=1e-5, atol=1e-5)

    def scanned(f):
        def body(w, _):
            g = jax.grad(lambda w, x: jnp.sum(jnp.sin(f(x, w))), argnums=(0, 1))(w, x)
            return w - 0.01 * g[0], g[1]
        return jax.jit(lambda w: jax.lax.scan(body, w, None, length=2))

    got, want = scanned(lambda x, w: conv(x, w, padding))(w), scanned(ref)(w)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("block_width", [1, 3, 4, 6, 20])
def test_column_blocked_band_equals_the_whole_band(block_width):
    """``banded_conv2d(block_width=b)`` (blocks of b output columns sharing one smaller band, the
    last one padded) gives the whole-row band's outputs and input/kernel gradients."""
    from separ_jax.model.layers import banded_conv2d

    x = jax.random.normal(jax.random.PRNGKey(1), (3, 11, 11, 5))
    w = jax.random.normal(jax.random.PRNGKey(2), (3, 3, 5, 4)) * 0.3
    for padding in ("SAME", "VALID"):
        loss = lambda b: (lambda x, w: jnp.sum(jnp.sin(banded_conv2d(x, w, padding, b))))
        np.testing.assert_allclose(banded_conv2d(x, w, padding, block_width),
                                   banded_conv2d(x, w, padding), rtol=1e-5, atol=1e-5)
        got = jax.grad(loss(block_width), argnums=(0, 1))(x, w)
        want = jax.grad(loss(None), argnums=(0, 1))(x, w)
        for a, b in zip(got, want):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_remat_changes_no_value_and_no_gradient():
    """``remat`` only trades memory for a recomputation: the sequence features and their
    parameter gradients are the same numbers."""
    plain = SeparModel(make_config("tiny", fov=FOV))
    remat = SeparModel(make_config("tiny", fov=FOV, remat=True))
    obs = jnp.asarray(binary_obs(7, (T, B, N)))
    reset = jnp.zeros((T, B, N), bool).at[0].set(True)
    carry = random_carry(8)

    def loss(model):
        return lambda p: jnp.sum(jnp.tanh(model.features_sequence(p, obs, carry, reset).z))

    np.testing.assert_allclose(loss(remat)(PARAMS), loss(plain)(PARAMS), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(jax.grad(loss(remat))(PARAMS)), jax.tree.leaves(jax.grad(loss(plain))(PARAMS))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_follower_observation_reads_only_obstacles_other_agents_and_own_path():
    """``observation = "follower"`` (SePar-Follower): the first convolution has 3 input channels,
    and the features change with planes 0 (obstacles), 3 (other agents) and 6 (own path) and
    with no other plane."""
    from separ_jax.model.config import FOLLOWER_PLANES

    model = SeparModel(make_config("tiny", fov=FOV, observation="follower"))
    params = model.init(jax.random.PRNGKey(0))
    kernel = params["params"]["features"]["vgg1_conv0"]["kernel"]
    assert kernel.shape[2] == len(FOLLOWER_PLANES) == 3
    features = jax.jit(model.features)
    zero, reset = model.initial_carry(B, N), jnp.zeros((B, N), bool)
    obs = binary_obs(11)
    base = np.asarray(features(params, jnp.asarray(obs), zero, reset).z)
    for plane in range(13):
        flipped = obs.copy()
        flipped[:, :, plane] = 1.0 - flipped[:, :, plane]
        moved = np.asarray(features(params, jnp.asarray(flipped), zero, reset).z)
        assert (np.abs(moved - base).max() > 0) == (plane in FOLLOWER_PLANES), plane


def test_unknown_observation_is_one_clear_error():
    from env.errors import InputError

    with pytest.raises(InputError, match="model observation='bogus'"):
        make_config("tiny", observation="bogus")
