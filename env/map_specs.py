"""Map specs: the user-facing names of maps (CLI ``--map``, ``TrainConfig.env.map``).

:func:`load_map` turns a spec into a :class:`env.maps.GridMap`. It is kept apart from
:mod:`env.maps` because a spec may name a warehouse preset, and :mod:`env.warehouse` builds on
:mod:`env.maps` (and :mod:`env.analysis`): resolving specs there would make the modules import
each other.
"""

from __future__ import annotations

import os

import numpy as np

from env import mazegen, warehouse
from env.errors import InputError
from env.maps import GridMap, _read_text, from_array, load_movingai_map, load_pogema_map, parse_pogema_string


def load_map(spec: str) -> GridMap:
    """Resolves a user-facing map spec.

    ``spec`` is one of: a warehouse preset name (``warehouse_small`` ...), ``FILE.yaml:NAME``
    (an entry of a POGEMA ``maps.yaml``), a MovingAI ``.map`` file, a POGEMA grid ``.txt`` file,
    or a ``.npy`` array (True/1 = obstacle), or a generated map (:mod:`env.mazegen`):
    ``generated:FAMILY:SEED`` (FAMILY ``mazes`` or ``random``, SEED a decimal integer in
    ``[0, 2**63)``: that map at its own size) or ``generated:FAMILY`` (the held-out map of seed 0;
    as a training ``env.map`` it names a stream of fresh maps, see :mod:`separ_jax.train`). A
    spec starting with ``generated:`` is always read so, never as a file name.

    Returns:
      the :class:`GridMap` (obstacles ``[H, W]`` bool).
    Raises:
      InputError: an unknown preset, a missing or malformed file.
    """
    if spec in warehouse.PRESETS:
        return warehouse.make_preset(spec)
    if spec.startswith(mazegen.PREFIX):
        return mazegen.load_generated(spec)
    base, sep, entry = spec.rpartition(":")
    if sep and base.endswith((".yaml", ".yml")) and entry:
        return load_pogema_map(base, entry)
    if spec.endswith((".yaml", ".yml")):
        raise InputError(f"{spec}: a maps.yaml holds several maps: name one as {spec}:NAME")
    if spec.endswith(".map"):
        return load_movingai_map(spec)
    if spec.endswith(".npy"):
        try:
            arr = np.load(spec, allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"{spec}: no such file") from None
        except (ValueError, OSError, EOFError) as e:  # EOFError: an empty or truncated file
            raise InputError(f"{spec}: not a readable .npy array ({e})") from None
        return from_array(arr, name=os.path.basename(spec))
    if os.path.exists(spec) or spec.endswith(".txt"):
        return parse_pogema_string(_read_text(spec), name=spec)
    presets = ", ".join(sorted(warehouse.PRESETS))
    raise InputError(f"{spec}: not a preset ({presets}) nor an existing map file")
