"""The feature extractor's CNN inside a ``lax.scan``: our convolution layer against the previous
one (the baseline, kept here verbatim), forward and forward + backward.

Training runs the CNN inside scans (the rollout's scan over time, the update's epochs x
minibatches), where XLA:CPU's convolution *gradient* has a slow path. The model's layer
(:class:`separ_jax.model.layers.Conv`) computes :func:`separ_jax.model.layers.conv2d`: on CPU
one banded (row-Toeplitz) matmul per layer, forward and backward by autodiff; elsewhere XLA's
convolution forward with a custom backward. The baseline, :class:`BaselineMatmulConv`, is the layer it replaced (im2col: shifted views
concatenated, one matmul, forward and backward by autodiff). Both build the tiny feature
extractor's CNN (two VGG blocks of three 3x3 convs and a 2x2 pool, the last conv, the two FC
layers) with the same parameters, on ``--batch`` binary observations of ``13 x m x m``, and
each timing is the median of ``--repeats`` runs of a jitted ``lax.scan`` over ``--steps``
batches (compile excluded), divided by the steps. The two outputs are checked equal.

    python benchmarks/conv_speed.py [--batch 1024] [--steps 3] [--repeats 5] [--fov 11] [--preset tiny]
                                         [--json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Callable

from benchmarks.machine_info import describe, machine


def _baseline_layer():
    import flax.linen as nn
    import jax.numpy as jnp

    class BaselineMatmulConv(nn.Module):
        """BASELINE (the previous layer): stride-1 conv as shifted views + one matmul."""

        features: int
        kernel_size: int
        padding: str = "SAME"
        kernel_init: Callable = nn.initializers.lecun_normal()
        bias_init: Callable = nn.initializers.zeros

        @nn.compact
        def __call__(self, x):
            k = self.kernel_size
            c_in = x.shape[-1]
            kernel = self.param("kernel", self.kernel_init, (k, k, c_in, self.features))
            bias = self.param("bias", self.bias_init, (self.features,))
            if self.padding == "SAME":
                lo = (k - 1) // 2
                x = jnp.pad(x, ((0, 0), (lo, k - 1 - lo), (lo, k - 1 - lo), (0, 0)))
            h, w = x.shape[1] - k + 1, x.shape[2] - k + 1
            views = [x[:, dy:dy + h, dx:dx + w, :] for dy in range(k) for dx in range(k)]
            return jnp.concatenate(views, axis=-1) @ kernel.reshape(k * k * c_in, self.features) + bias

    return BaselineMatmulConv


def _cnn(conv_cls, cfg):
    import flax.linen as nn
    import jax.numpy as jnp

    class CNN(nn.Module):
        @nn.compact
        def __call__(self, obs):
            c1, c2 = cfg.conv_channels
            x = jnp.transpose(obs, (0, 2, 3, 1))
            for i, ch in enumerate((c1, c2)):
                for j in range(3):
                    x = nn.relu(conv_cls(ch, 3, padding="SAME", name=f"vgg{i + 1}_conv{j}")(x))
                x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")
            x0 = nn.relu(conv_cls(cfg.feature_dim, cfg.pooled_size, padding="VALID", name="final_conv")(x))
            x0 = x0.reshape((x.shape[0], cfg.feature_dim))
            x1 = nn.Dense(cfg.feature_dim, name="fc2")(nn.relu(nn.Dense(cfg.feature_dim, name="fc1")(x0)))
            return nn.relu(x0 + x1)

    return CNN()


def run(batch: int, steps: int, repeats: int, fov: int, preset: str = "tiny") -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from separ_jax.model import make_config
    from separ_jax.model.layers import Conv

    cfg = make_config(preset, fov=fov)
    obs = (jax.random.uniform(jax.random.PRNGKey(0), (steps, batch, 13, fov, fov)) < 0.2).astype(jnp.float32)
    ours, base = _cnn(Conv, cfg), _cnn(_baseline_layer(), cfg)
    params = ours.init(jax.random.PRNGKey(1), obs[0, :2])

    def programs(model):
        def forward(p, obs):
            return jax.lax.scan(lambda c, o: (c + jnp.sum(model.apply(p, o)), None), 0.0, obs)[0]

        def gradient(p, obs):
            def body(acc, o):
                g = jax.grad(lambda q: jnp.sum(model.apply(q, o) ** 2))(p)
                return jax.tree.map(jnp.add, acc, g), None
            return jax.lax.scan(body, jax.tree.map(jnp.zeros_like, p), obs)[0]

        return jax.jit(forward), jax.jit(gradient)

    def ms(fn):
        jax.block_until_ready(fn(params, obs))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, obs))
            times.append(time.perf_counter() - t0)
        return 1e3 * statistics.median(times) / steps

    (f_ours, g_ours), (f_base, g_base) = programs(ours), programs(base)
    np.testing.assert_allclose(ours.apply(params, obs[0]), base.apply(params, obs[0]), rtol=1e-4, atol=1e-4)
    row = {"preset": preset, "batch": batch, "fov": fov, "steps": steps, "repeats": repeats,
           "forward_ms": ms(f_ours), "baseline_forward_ms": ms(f_base),
           "gradient_ms": ms(g_ours), "baseline_gradient_ms": ms(g_base)}
    row["forward_speedup"] = row["baseline_forward_ms"] / row["forward_ms"]
    row["gradient_speedup"] = row["baseline_gradient_ms"] / row["gradient_ms"]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--fov", type=int, default=11)
    ap.add_argument("--preset", default="tiny", help="model preset whose CNN is built (tiny, small, paper)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if min(a.batch, a.steps, a.repeats) < 1 or a.fov < 5 or a.fov % 2 == 0:
        print("conv_speed: error: --batch, --steps, --repeats must be positive and --fov odd >= 5", file=sys.stderr)
        return 2
    m = machine()
    row = run(a.batch, a.steps, a.repeats, a.fov, a.preset)
    if a.json:
        print(json.dumps({"machine": m, **row}))
        return 0
    print(f"machine: {describe(m)}")
    print(f"{a.preset} CNN, {a.batch} observations of 13 x {a.fov} x {a.fov}, in a lax.scan, ms per batch:")
    print("| pass | ours (layers.Conv) | baseline (im2col matmul) | speed-up |")
    print("|---|---|---|---|")
    print(f"| forward | {row['forward_ms']:.1f} | {row['baseline_forward_ms']:.1f} | {row['forward_speedup']:.2f}x |")
    print(f"| forward + backward | {row['gradient_ms']:.1f} | {row['baseline_gradient_ms']:.1f} | "
          f"{row['gradient_speedup']:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
