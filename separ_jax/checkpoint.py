"""Checkpoints: one msgpack file per checkpoint, written atomically, no pickled code.

A checkpoint holds a pytree of arrays (the whole training state: parameters, optimiser state,
environment states, LSTM carries, PRNG keys, iteration) and a JSON-able metadata dict (the
resolved config, the iteration). It is written to a temporary file in the same directory,
flushed and fsynced, then renamed over the target, so a run killed at any moment leaves either
the previous checkpoint or the new one, never a torn file. Loading checks every leaf's shape
and dtype against a template built from the config, so a checkpoint of another model shape or
a corrupt file is a one-line :class:`env.errors.InputError`.
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import jax
import numpy as np
from flax import serialization

from env.errors import InputError

FORMAT = "separ-jax-checkpoint-v1"
FILENAME = "checkpoint.msgpack"


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically (temp file in the same directory + rename)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically (:func:`atomic_write_bytes`)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def _leaves_with_paths(tree) -> list[tuple[str, Any]]:
    return [(jax.tree_util.keystr(p), x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def save(path: str, tree, meta: dict) -> None:
    """Saves ``tree`` (arrays) and ``meta`` (JSON-able) to ``path`` atomically."""
    leaves = [np.asarray(x) for _, x in _leaves_with_paths(tree)]
    payload = {
        "format": FORMAT,
        "meta": json.dumps(meta, sort_keys=True),
        "leaves": {str(i): x for i, x in enumerate(leaves)},
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(payload))


def read_meta(path: str) -> dict:
    """The metadata of a checkpoint file: a dict (validates the format; what the dict must hold
    is the reader's to check, e.g. :func:`separ_jax.policy_io.load_policy`)."""
    return _read(path)[0]


def _read(path: str) -> tuple[dict, dict]:
    if os.path.isdir(path):
        path = os.path.join(path, FILENAME)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise InputError(f"{path}: no such checkpoint file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None
    try:
        payload = serialization.msgpack_restore(raw)
        if payload.get("format") != FORMAT:
            raise ValueError
        meta = json.loads(payload["meta"])
        leaves = payload["leaves"]
        if not isinstance(meta, dict) or not isinstance(leaves, dict):
            raise ValueError  # readers index both: anything else is not one of ours
    except Exception:
        raise InputError(f"{path}: not a separ-jax checkpoint, or the file is corrupt") from None
    return meta, leaves


def load(path: str, template) -> tuple[Any, dict]:
    """Restores a checkpoint into the structure of ``template``.

    Returns ``(tree, meta)``. Raises InputError when the file is corrupt or its shapes differ.
    """
    meta, leaves = _read(path)
    named = _leaves_with_paths(template)
    if len(leaves) != len(named):
        raise InputError(f"{path}: checkpoint has {len(leaves)} arrays, this model/config expects {len(named)} (another model shape?)")
    return _restore(path, leaves, template, range(len(named))), meta


def load_ends(path: str, head, tail=None) -> tuple[Any, Any, dict]:
    """Restores only the first leaves of a checkpoint into ``head``'s structure and its last
    leaves into ``tail``'s (``None``: none), e.g. the parameters (a training state's first
    field) and the value moments (its last) without a template of the whole state.

    Returns ``(head tree, tail tree, meta)``; InputError as :func:`load`.
    """
    meta, leaves = _read(path)
    n_head, n_tail = len(jax.tree.leaves(head)), len(jax.tree.leaves(tail))
    if len(leaves) < n_head + n_tail:
        raise InputError(f"{path}: checkpoint has {len(leaves)} arrays, this model/config expects at least "
                         f"{n_head + n_tail} (another model shape?)")
    first = _restore(path, leaves, head, range(n_head))
    last = _restore(path, leaves, tail, range(len(leaves) - n_tail, len(leaves))) if tail is not None else None
    return first, last, meta


def _restore(path: str, leaves: dict, template, indices) -> Any:
    """``template``'s structure filled with the stored arrays at ``indices`` (shape-checked)."""
    named = _leaves_with_paths(template)
    restored = []
    for i, (name, want) in zip(indices, named):
        got = leaves.get(str(i))
        if not hasattr(got, "shape") or not hasattr(got, "dtype"):
            raise InputError(f"{path}: not a separ-jax checkpoint, or the file is corrupt (array {i} is missing)")
        # The template may hold arrays or shapes only (jax.ShapeDtypeStruct, from jax.eval_shape).
        if not hasattr(want, "dtype"):
            want = np.asarray(want)
        shape, dtype = tuple(want.shape), np.dtype(want.dtype)
        if got.shape != shape or got.dtype != dtype:
            raise InputError(
                f"{path}: {name} is {got.dtype}{list(got.shape)} in the checkpoint, {dtype}{list(shape)} here (another model shape or config?)"
            )
        restored.append(got)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), restored)
