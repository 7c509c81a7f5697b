"""Trained SePar policies shipped inside the package (SPEC §9), loadable by name.

``separ eval --checkpoint pretrained:NAME`` and :func:`separ_jax.driver.load_policy`
(``"pretrained:NAME"``) read them; :func:`load` is the Python entry point::

    from separ_jax import pretrained
    config, params = pretrained.load("warehouse_small")
    print(pretrained.card("warehouse_small")["results"])

Each policy is two files in this directory:

* ``NAME.msgpack``: a *policy file* (:func:`separ_jax.driver.save_policy`): the network's
  parameters and the value normaliser's moments only (no optimiser or environment state, so a
  tiny policy is a few hundred KiB), with the training config in its metadata;
* ``NAME.json``: the model card: how it was trained (``command``, ``config``, ``seed``,
  ``agent_steps``, ``wall_s``, ``machine``, ``init_from`` for a curriculum stage) and what it
  reaches (``results``: a list of evaluations, each with the exact ``command``, its settings and
  the greedy / PIBT numbers). ``NAME.md`` is the same card for people.

A card's first result is a small instance that ``tests/test_pretrained.py`` re-evaluates.
"""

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


def load(name: str):
    """``(config, params)`` of shipped policy ``name``: the training config
    (:class:`separ_jax.config.TrainConfig`, ``devices = 1``) and the network parameters."""
    from separ_jax.driver import load_policy

    return load_policy(path(name))
