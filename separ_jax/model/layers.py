"""Small building blocks shared by the network parts: MAT's initialisation and dense layers.

MAT initialises every linear layer orthogonally with zero bias; a layer followed by a (G/Re)LU
gets gain sqrt(2) (PyTorch's ``calculate_gain('relu')``), every other layer — attention
projections, residual MLP outputs, heads — gain 0.01 (a fresh network's residual branches are
nearly silent and its policy nearly uniform). :class:`Conv` is a drop-in ``nn.Conv`` computed
by :func:`conv2d`, the convolution that is fast on the default backend.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

RELU_GAIN = math.sqrt(2.0)
"""Orthogonal gain for a layer followed by ReLU/GELU."""

SMALL_GAIN = 0.01
"""MAT's gain for every layer not followed by an activation."""


def orthogonal(gain: float):
    """Orthogonal kernel initialiser with ``gain``."""
    return nn.initializers.orthogonal(scale=gain)


def stacked_orthogonal(gain: float, parts: int):
    """Initialiser for a fused kernel ``[d_in, parts * d_out]``: ``parts`` independent orthogonal
    blocks side by side, so a fused q/k/v projection starts exactly like three separate ones."""

    def init(key, shape, dtype=jnp.float32):
        d_in, d_total = shape
        keys = jax.random.split(key, parts)
        base = nn.initializers.orthogonal(scale=gain)
        return jnp.concatenate([base(k, (d_in, d_total // parts), dtype) for k in keys], axis=-1)

    return init


def dense(features: int, gain: float, *, use_bias: bool = True, name: str | None = None,
          parts: int = 1) -> nn.Dense:
    """``nn.Dense`` with MAT's orthogonal init (``parts`` > 1: a fused kernel of equal blocks)."""
    init = orthogonal(gain) if parts == 1 else stacked_orthogonal(gain, parts)
    return nn.Dense(features, use_bias=use_bias, kernel_init=init,
                    bias_init=nn.initializers.zeros, name=name)


class ResidualMLP(nn.Module):
    """MAT's block MLP: ``Dense(d) -> GELU -> Dense(d)``; [..., d] -> [..., d]."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.gelu(dense(self.features, RELU_GAIN, name="fc1")(x))
        return dense(self.features, SMALL_GAIN, name="fc2")(x)


class Head(nn.Module):
    """MAT's output head ``Dense(d) -> GELU -> LayerNorm -> Dense(out)``: [..., d] -> [..., out]."""

    hidden: int
    out: int
    out_gain: float = SMALL_GAIN

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.gelu(dense(self.hidden, RELU_GAIN, name="fc1")(x))
        x = nn.LayerNorm(name="ln")(x)
        return dense(self.out, self.out_gain, name="fc2")(x)


def _conv_forward(x: jax.Array, kernel: jax.Array, padding: str) -> jax.Array:
    """Stride-1 ``x [B, H, W, C_in]`` * ``kernel [k, k, C_in, C_out]`` (channels-last)."""
    return jax.lax.conv_general_dilated(x, kernel, (1, 1), padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _same_pads(k: int) -> tuple[int, int]:
    lo = (k - 1) // 2
    return lo, k - 1 - lo


@functools.lru_cache(maxsize=None)
def _band_selector(width_in: int, width_out: int, k: int) -> np.ndarray:
    """``[W_in, W_out, k]`` 0/1: input column ``i`` feeds output column ``o`` through tap ``d``
    when ``i = o + d`` (a stride-1 convolution along one image row)."""
    sel = np.zeros((width_in, width_out, k), np.float32)
    for o in range(width_out):
        for d in range(k):
            sel[o + d, o, d] = 1.0
    return sel


def banded_conv2d(x: jax.Array, kernel: jax.Array, padding: str,
                  block_width: int | None = None) -> jax.Array:
    """The same convolution as :func:`conv2d`, computed as one matrix product per layer.

    Each output row is the ``k`` (padded) input rows it covers, flattened and concatenated, times
    a banded matrix built from the kernel (the kernel's taps placed on the diagonals; a
    row-Toeplitz matrix). Done over the whole row (``block_width`` None or >= ``W_out``) that is
    ``[B * H_out, k * W_p * C_in] @ [k * W_p * C_in, W_out * C_out]``: ``W_p / k`` times the
    convolution's multiply-adds, but at matmul speed, where XLA:CPU's convolution over few
    channels keeps the vector units idle; its gradient is two more matmuls plus a sum over the
    band (autodiff, no slow in-loop convolution gradient).

    With ``block_width = b`` the output columns are cut into blocks of ``b`` (the last one
    padded), each reading its ``b + k - 1`` input columns, and all blocks share one smaller band
    matrix ``[k * (b + k - 1) * C_in, b * C_out]``: ``(b + k - 1) / k`` times the multiply-adds
    (2x for ``b = 4``, ``k = 3``) in one matmul with ``ceil(W_out / b)`` times the rows.

    Args/returns as :func:`conv2d`; ``block_width`` (static): columns per block, None = the row.
    """
    b, _, _, c_in = x.shape
    k, c_out = kernel.shape[0], kernel.shape[-1]
    if padding == "SAME":
        lo, hi = _same_pads(k)
        x = jnp.pad(x, ((0, 0), (lo, hi), (lo, hi), (0, 0)))
    h_p, w_p = x.shape[1], x.shape[2]
    h_out, w_out = h_p - k + 1, w_p - k + 1
    width = w_out if block_width is None else max(1, min(block_width, w_out))
    blocks = -(-w_out // width)
    extra = blocks * width - w_out
    if extra:  # zero columns so that the last block is whole; their outputs are dropped
        x = jnp.pad(x, ((0, 0), (0, 0), (0, extra), (0, 0)))
    span = width + k - 1
    if blocks == 1:
        rows = x.reshape(b, h_p, 1, w_p * c_in)
    else:
        rows = jnp.stack([x[:, :, j * width:j * width + span] for j in range(blocks)], 2)
        rows = rows.reshape(b, h_p, blocks, span * c_in)
    covered = jnp.concatenate([rows[:, dy:dy + h_out] for dy in range(k)], -1)  # [B, H', nb, k*span*C_in]
    band = jnp.einsum("iod,ydcf->yicof", _band_selector(span, width, k), kernel)
    band = band.reshape(k * span * c_in, width * c_out)
    y = covered.reshape(b * h_out * blocks, k * span * c_in) @ band
    y = y.reshape(b, h_out, blocks * width, c_out)
    return y[:, :, :w_out] if extra else y


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def xla_conv2d(x: jax.Array, kernel: jax.Array, padding: str) -> jax.Array:
    """XLA's convolution with a backward pass that stays fast inside loops.

    Args/returns as :func:`conv2d`.

    Why a custom VJP: XLA:CPU runs a convolution's *weight gradient* (a convolution that
    contracts over the batch) inside a ``lax.scan``/``while`` body far slower than the forward
    convolution, and training runs its updates inside scans. Here the forward pass is XLA's own
    convolution; the backward pass is ``dx`` = a forward convolution of the cotangent with the
    flipped kernel and ``dkernel`` = ``k*k`` matrix products of shifted views of ``x`` with the
    cotangent, both straight-line work with no slow path.
    """
    return _conv_forward(x, kernel, padding)


def _conv2d_fwd(x, kernel, padding):
    return _conv_forward(x, kernel, padding), (x, kernel)


def _conv2d_bwd(padding, residuals, g):
    x, kernel = residuals
    k = kernel.shape[0]
    h_out, w_out = g.shape[1], g.shape[2]
    if padding == "SAME":
        lo, hi = _same_pads(k)
        xp = jnp.pad(x, ((0, 0), (lo, hi), (lo, hi), (0, 0)))
        back = (hi, lo)  # dx of a SAME conv: a SAME-sized conv of g, pads swapped
    else:
        xp, back = x, (k - 1, k - 1)  # dx of a VALID conv: a full conv of g
    dx = jax.lax.conv_general_dilated(g, jnp.flip(kernel, (0, 1)).transpose(0, 1, 3, 2), (1, 1),
                                      (back, back), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    c_in, c_out = x.shape[-1], g.shape[-1]
    g_flat = g.reshape(-1, c_out)
    dk = jnp.stack([
        xp[:, dy:dy + h_out, dx_:dx_ + w_out, :].reshape(-1, c_in).T @ g_flat
        for dy in range(k) for dx_ in range(k)
    ]).reshape(k, k, c_in, c_out)
    return dx, dk


xla_conv2d.defvjp(_conv2d_fwd, _conv2d_bwd)


def conv2d(x: jax.Array, kernel: jax.Array, padding: str) -> jax.Array:
    """Stride-1 2-D convolution, computed the way that is fastest on the default backend.

    Args:
      x: ``[B, H, W, C_in]`` float32 (channels-last).
      kernel: ``[k, k, C_in, C_out]`` (HWIO, ``nn.Conv``'s layout).
      padding: ``"SAME"`` or ``"VALID"`` (static).
    Returns:
      ``[B, H', W', C_out]`` (``H' = H`` for SAME, ``H - k + 1`` for VALID), the same numbers
      as ``nn.Conv`` without bias (to float32 rounding: the sums run in another order).

    On CPU: :func:`banded_conv2d` (one matmul per layer, faster there than
    :func:`xla_conv2d`); elsewhere (GPU/TPU, where the vendor convolutions are fast):
    :func:`xla_conv2d`. The choice is made when the program is traced.
    """
    if jax.default_backend() == "cpu":
        return banded_conv2d(x, kernel, padding)
    return xla_conv2d(x, kernel, padding)


class Conv(nn.Module):
    """A stride-1 k x k convolution layer (:func:`conv2d` + bias), a drop-in for ``nn.Conv``.

    Same parameters as ``nn.Conv`` (``kernel [k, k, C_in, C_out]``, ``bias [C_out]``), the same
    result (``SAME`` or ``VALID`` padding, channels-last), computed by :func:`conv2d` (no
    XLA:CPU slow in-loop convolution gradient).
    """

    features: int
    kernel_size: int
    padding: str = "SAME"
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """``x [B, H, W, C_in]`` -> ``[B, H', W', C_out]`` (H' = H for SAME, H - k + 1 for VALID)."""
        if self.padding not in ("SAME", "VALID"):
            raise ValueError(f"padding must be SAME or VALID, got {self.padding!r}")
        k = self.kernel_size
        kernel = self.param("kernel", self.kernel_init, (k, k, x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        return conv2d(x, kernel, self.padding) + bias
