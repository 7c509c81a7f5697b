"""Replaying POGEMA benchmark scenarios exactly.

A POGEMA ``*-scenarios.yaml`` lists, per (map, seed), explicit starts ``agents_xy`` and goals
``targets_xy`` for the largest agent count; a run with fewer agents uses the first N. In the
lifelong files each agent's ``targets_xy`` entry is its whole goal sequence. Coordinates are
``(row, col)`` (POGEMA's x is the row). :func:`pogema_instance` turns one entry into a map and
an :class:`env.environment.Instance`; :func:`pogema_env_config` maps the settings of a
``*-eval-config.yaml`` onto an :class:`EnvConfig` (``on_target: nothing`` -> ``mapf``,
``restart`` -> ``lmapf``, ``collision_system: soft`` -> ``pogema_soft``).
"""

from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from env.environment import Instance
from env.errors import InputError
from env.maps import GridMap, load_pogema_maps_yaml, load_yaml
from env.types import EnvConfig


@dataclasses.dataclass(frozen=True, eq=False)
class PogemaScenario:
    """One scenario entry: ``starts [N, 2]`` and per-agent goal sequences (``[L_i, 2]`` each)."""

    name: str
    map_name: str
    seed: int
    starts: np.ndarray
    goals: tuple
    lifelong: bool


_INT32 = np.iinfo(np.int32)


def _cells(value, what: str) -> np.ndarray:
    """``value`` (a list of ``[row, col]`` integer pairs) as ``[K, 2]`` int32, K >= 1.

    Strict, because numpy's own conversion is not: it truncates floats (``2.5`` -> 2), takes
    booleans as 0/1, and wraps integers beyond int32. Raises ``ValueError(what ...)``.
    """
    try:
        # dtype=object keeps every element as YAML gave it (a mixed [0, true] would be ints).
        arr = np.asarray(value, dtype=object)
    except (ValueError, TypeError):
        raise ValueError(f"{what} is not a list of [row, col] pairs") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise ValueError(f"{what} is not a non-empty list of [row, col] pairs")
    flat = arr.ravel().tolist()
    if not all(type(x) is int for x in flat):  # bool, float, str, a nested list ...
        raise ValueError(f"{what} holds non-integer coordinates")
    if min(flat) < _INT32.min or max(flat) > _INT32.max:
        raise ValueError(f"{what} holds a coordinate beyond 32 bits")
    return np.asarray(flat, dtype=np.int32).reshape(-1, 2)


def _file_key(path: str) -> tuple[str, int, int]:
    """``(path, mtime ns, size)``: the caches below see a file rewritten in place as a new file."""
    try:
        st = os.stat(path)
    except OSError:
        return path, -1, -1  # the reader reports the missing file
    return path, st.st_mtime_ns, st.st_size


def load_pogema_scenarios(path: str) -> tuple[PogemaScenario, ...]:
    """Parses (once per file version per process; the files are megabytes) every scenario entry of ``path``.

    Each entry needs ``map_name``, an integer ``seed``, ``agents_xy`` (N ``[row, col]`` integer
    pairs) and ``targets_xy`` (N pairs, or N non-empty lists of pairs for lifelong files).
    Raises:
      InputError: one line naming the file and the scenario entry for anything else.
    """
    return _load_pogema_scenarios(*_file_key(path))


@functools.lru_cache(maxsize=8)
def _load_pogema_scenarios(path: str, mtime_ns: int, size: int) -> tuple[PogemaScenario, ...]:
    data = load_yaml(path)
    entries = data.get("scenarios") if isinstance(data, dict) else None
    if not isinstance(entries, dict) or not entries:
        raise InputError(f"{path}: no 'scenarios' mapping: not a POGEMA scenarios file")
    out = []
    for key, entry in entries.items():
        if not isinstance(entry, dict) or not {"map_name", "seed", "agents_xy", "targets_xy"} <= set(entry):
            raise InputError(f"{path}: scenario {key!r} is malformed (needs map_name, seed, agents_xy, targets_xy)")
        seed = entry["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise InputError(f"{path}: scenario {key!r}: seed must be an integer, got {seed!r}")
        raw = entry["targets_xy"]
        try:
            starts = _cells(entry["agents_xy"], "agents_xy")
            if not isinstance(raw, list) or not raw:
                raise ValueError("targets_xy is not a non-empty list")
            # Lifelong files give each agent a list of pairs; one-shot files one pair.
            lifelong = isinstance(raw[0], list) and bool(raw[0]) and isinstance(raw[0][0], list)
            goals = tuple(_cells(g if lifelong else [g], f"targets_xy entry {i}") for i, g in enumerate(raw))
        except ValueError as e:
            raise InputError(f"{path}: scenario {key!r}: {e}") from None
        if len(goals) != len(starts):
            raise InputError(f"{path}: scenario {key!r} has {len(starts)} starts but {len(goals)} goal lists")
        out.append(PogemaScenario(name=str(key), map_name=str(entry["map_name"]), seed=seed,
                                  starts=starts, goals=goals, lifelong=lifelong))
    return tuple(out)


def find_scenario(path: str, map_name: str, seed: int) -> PogemaScenario:
    """The entry of ``path`` for ``map_name`` and ``seed``."""
    for scen in load_pogema_scenarios(path):
        if scen.map_name == map_name and scen.seed == seed:
            return scen
    raise InputError(f"{path}: no scenario for map {map_name!r} with seed {seed}")


def pogema_instance(
    scenarios_path: str, map_name: str, seed: int, num_agents: int, maps_path: str | None = None
) -> tuple[GridMap, Instance]:
    """The map and the first ``num_agents`` agents of one scenario entry.

    ``maps_path`` defaults to the ``maps.yaml`` beside the scenarios file.
    """
    scen = find_scenario(scenarios_path, map_name, seed)
    if not 1 <= num_agents <= len(scen.starts):
        raise InputError(f"{scenarios_path}: scenario {scen.name} has {len(scen.starts)} agents, asked for {num_agents}")
    maps_path = maps_path or os.path.join(os.path.dirname(scenarios_path), "maps.yaml")
    maps = _maps(maps_path)
    if map_name not in maps:
        raise InputError(f"{maps_path}: no map named {map_name!r} (scenario {scen.name})")
    instance = Instance(
        starts=scen.starts[:num_agents], goals=list(scen.goals[:num_agents]),
        name=f"{os.path.basename(scenarios_path)}:{scen.name}",
    )
    return maps[map_name], instance


def _maps(path: str) -> dict:
    return _maps_of(*_file_key(path))


@functools.lru_cache(maxsize=8)
def _maps_of(path: str, mtime_ns: int, size: int) -> dict:
    return load_pogema_maps_yaml(path)


def pogema_env_config(eval_config_path: str, num_agents: int, **overrides) -> EnvConfig:
    """An :class:`EnvConfig` equivalent to the ``environment:`` part of a POGEMA eval config."""
    data = load_yaml(eval_config_path)
    env = data.get("environment") if isinstance(data, dict) else None
    if not isinstance(env, dict):
        raise InputError(f"{eval_config_path}: no 'environment' mapping: not a POGEMA eval config")
    on_target = env.get("on_target", "finish")
    tasks = {"nothing": "mapf", "restart": "lmapf"}
    if on_target not in tasks:
        raise InputError(f"{eval_config_path}: on_target {on_target!r} is not supported (nothing or restart)")
    rules = {"soft": "pogema_soft"}
    collision = env.get("collision_system", "soft")
    if collision not in rules:
        raise InputError(f"{eval_config_path}: collision_system {collision!r} is not supported (soft)")
    return EnvConfig(
        num_agents=num_agents, max_steps=int(env.get("max_episode_steps", 256)),
        task=tasks[on_target], collision=rules[collision], **overrides,
    )
