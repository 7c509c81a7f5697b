"""Trained SePar policies shipped inside the package (SPEC §9), loadable by name.

``separ eval --checkpoint pretrained:NAME`` and :func:`separ_jax.policy_io.load_policy`
(``"pretrained:NAME"``) read them; :func:`load` is the Python entry point::

    from separ_jax import pretrained
    config, params = pretrained.load("warehouse_small")
    print(pretrained.card("warehouse_small")["results"])

Each policy is two files in this directory:

* ``NAME.msgpack``: a *policy file* (:func:`separ_jax.policy_io.save_policy`): the network's
  parameters and the value normaliser's moments only (no optimiser or environment state, so a
  tiny policy is a few hundred KiB), with the training config in its metadata;
* ``NAME.json``: the model card: how it was trained (``command``, ``config``, ``seed``,
  ``agent_steps``, ``wall_s``, ``machine``, ``init_from`` for a curriculum stage) and what it
  reaches (``results``: a list of evaluations, each with the exact ``command``, its settings and
  the greedy / PIBT numbers). ``NAME.md`` is the same card for people.

A card's first result is a small instance that ``tests/test_pretrained.py`` re-evaluates.
"""

from __future__ import annotations

from separ_jax.pretrained.registry import DIRECTORY, NAMES, PREFIX, available, card, is_pretrained, path

__all__ = ["DIRECTORY", "NAMES", "PREFIX", "available", "card", "is_pretrained", "load", "path"]


def load(name: str):
    """``(config, params)`` of shipped policy ``name``: the training config
    (:class:`separ_jax.config.TrainConfig`, ``devices = 1``) and the network parameters."""
    from separ_jax.policy_io import load_policy

    return load_policy(path(name))
