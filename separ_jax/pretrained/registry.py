"""Where the shipped policies are and what they are called (no JAX, no training code): the
names, policy files and model cards of :mod:`separ_jax.pretrained`. Kept apart from the
package's :func:`separ_jax.pretrained.load` so that :mod:`separ_jax.driver` can resolve
``pretrained:NAME`` without importing the loader that imports it."""

from __future__ import annotations

import json
import os

from env.errors import InputError

PREFIX = "pretrained:"
DIRECTORY = os.path.dirname(os.path.abspath(__file__))
# The names SPEC §9 / issue 13 promise; :func:`available` lists those shipped in this copy.
NAMES = ("warehouse_small", "warehouse_large", "mazes")


def available() -> list[str]:
    """The names of the policies shipped in this installation (sorted)."""
    return sorted(f[: -len(".msgpack")] for f in os.listdir(DIRECTORY)
                  if f.endswith(".msgpack") and os.path.exists(os.path.join(DIRECTORY, f[: -len(".msgpack")] + ".json")))


def is_pretrained(spec: str) -> bool:
    """Whether a checkpoint spec names a shipped policy (``pretrained:NAME``)."""
    return isinstance(spec, str) and spec.startswith(PREFIX)


def path(name: str) -> str:
    """The policy file of shipped policy ``name`` (``NAME`` or ``pretrained:NAME``).

    Raises:
      InputError: no policy of that name is shipped (the message lists those that are).
    """
    name = name[len(PREFIX):] if is_pretrained(name) else name
    file = os.path.join(DIRECTORY, f"{name}.msgpack")
    if not name or os.sep in name or "/" in name or not os.path.isfile(file):
        have = ", ".join(available()) or "none"
        raise InputError(f"{PREFIX}{name}: no such pretrained policy (shipped: {have})")
    return file


def card(name: str) -> dict:
    """The model card (a dict, see the module docstring) of shipped policy ``name``."""
    file = path(name)[: -len(".msgpack")] + ".json"
    try:
        with open(file, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise InputError(f"{file}: cannot read the model card ({e})") from None
