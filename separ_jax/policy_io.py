"""Policy files: a trained network's parameters read from and written to disk, knowing only the
model config (no trainer, no map, no distance table)::

    from separ_jax.policy_io import load_policy, save_policy
    config, params = load_policy("pretrained:warehouse_small")   # or a run dir, a checkpoint file
    save_policy("best.msgpack", "runs/demo")                      # the network of a run

A *policy spec* is a run directory (its ``checkpoint.msgpack``), a training checkpoint, a policy
file (:func:`save_policy`: parameters and value moments only) or ``pretrained:NAME`` (a policy
shipped in :mod:`separ_jax.pretrained`). Every file records its training config in its metadata;
the parameter shapes follow from that config's model alone (:func:`policy_template`), and a
training checkpoint's parameters are its first arrays and its value moments its last (the order
of :class:`separ_jax.train.RunnerState`), so neither needs the rest of the training state.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from env.errors import InputError
from separ_jax import checkpoint
from separ_jax.config import TrainConfig, flatten, from_dict
from separ_jax.pretrained import registry as pretrained

POLICY_KIND = "separ-jax-policy-v1"
"""The metadata ``kind`` of a policy file (a training checkpoint has none)."""


def policy_file(spec: str) -> str:
    """The file behind a policy spec (see the module docstring); InputError for an unknown
    pretrained name."""
    if pretrained.is_pretrained(spec):
        return pretrained.path(spec)
    return os.path.join(spec, checkpoint.FILENAME) if os.path.isdir(spec) else spec


def config_of(meta: dict, path: str) -> TrainConfig:
    """The training config recorded in a checkpoint's metadata; InputError naming ``path`` if it
    has none or it does not validate."""
    raw = meta.get("config")
    if not isinstance(raw, dict):
        what = "has no config" if raw is None else f"has a config that is not an object ({type(raw).__name__})"
        raise InputError(f"{path}: the checkpoint's metadata {what}: not a separ-jax training checkpoint")
    try:
        return from_dict(raw)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def policy_template(config: TrainConfig) -> dict:
    """Shapes (``jax.ShapeDtypeStruct``) of what a policy file holds: ``{"params", "value_stats"}``
    (``value_stats`` None without ``ppo.value_norm``). Nothing is computed."""
    from separ_jax.losses import ValueStats
    from separ_jax.model.api import SeparModel

    model = SeparModel(config.model.model_config(config.env.fov))
    params = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    stats = jax.eval_shape(ValueStats.zeros) if config.ppo.value_norm else None
    return {"params": params, "value_stats": stats}


def read_policy(spec: str) -> tuple[TrainConfig, dict, dict]:
    """``(config, tree, meta)`` of a policy spec: ``tree = {"params", "value_stats"}``, shape-checked
    against the recorded config's model; ``config`` has ``devices = 1`` (a policy trained
    data-parallel is evaluated on one device).

    Raises:
      InputError: a missing or corrupt file, an unknown pretrained name, metadata without a
        valid config, or arrays of another shape (one line naming the file).
    """
    path = policy_file(spec)
    meta = checkpoint.read_meta(path)
    config = dataclasses.replace(config_of(meta, path), devices=1)
    template = policy_template(config)
    if meta.get("kind") == POLICY_KIND:
        tree, meta = checkpoint.load(path, template)
    else:
        params, stats, meta = checkpoint.load_ends(path, template["params"], template["value_stats"])
        tree = {"params": params, "value_stats": stats}
    return config, tree, meta


def load_policy(spec: str) -> tuple[TrainConfig, dict]:
    """``(config, params)`` of a policy spec (see :func:`read_policy`)."""
    config, tree, _ = read_policy(spec)
    return config, tree["params"]


def save_policy(path: str, source: str, extra_meta: dict | None = None) -> dict:
    """Writes the network of ``source`` (a policy spec) to ``path`` atomically: parameters and
    value moments, with the training config, the iteration and ``extra_meta`` in the metadata.
    The file loads wherever a checkpoint does (``separ eval --checkpoint``, ``init_from``).
    Returns the metadata."""
    config, tree, meta = read_policy(source)
    out = {"kind": POLICY_KIND, "config": flatten(config), "iteration": meta.get("iteration", 0)}
    out.update(extra_meta or {})
    checkpoint.save(path, tree, out)
    return out
