"""Helpers shared by the model tests."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def random_params(shapes, rng: np.random.Generator):
    """Params of the structure ``shapes`` (e.g. ``jax.eval_shape(model.init, key)``), every leaf
    drawn at O(1) scale: kernels ~ N(0, 1.5²/fan_in), LayerNorm scales ~ 1 + N(0, 0.3²), biases
    ~ N(0, 0.3²). MAT's 0.01 output gains would make the logits nearly uniform and comparisons of
    decoding paths weak. Drawn in numpy: no compile time."""
    leaves, tree = jax.tree_util.tree_flatten_with_path(shapes)
    new = []
    for path, leaf in leaves:
        noise = rng.standard_normal(leaf.shape).astype(np.float32)
        if leaf.ndim >= 2:
            new.append(noise * np.float32(1.5 / np.sqrt(np.prod(leaf.shape[:-1]))))
        elif jax.tree_util.keystr(path).endswith("['scale']"):
            new.append(1.0 + 0.3 * noise)
        else:
            new.append(0.3 * noise)
    return jax.tree_util.tree_unflatten(tree, [jnp.asarray(x) for x in new])
