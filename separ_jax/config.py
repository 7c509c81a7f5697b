"""Training configuration: typed frozen dataclasses, named presets, TOML files and overrides.

One loader serves the CLI and the library: :func:`resolve_config` starts from a preset, applies
a TOML file (sections = the nested dataclasses), then ``key=value`` overrides with dotted keys
(``ppo.lr=3e-4``, ``env.agents=16``). Every field is read by the training code; unknown keys,
wrong types and bad values are one-line :class:`env.errors.InputError` messages naming the key.
The resolved config is written to the run directory as TOML (:func:`to_toml`), and reloads to
the identical value.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import typing
from typing import Any

from env.errors import InputError


@dataclasses.dataclass(frozen=True)
class EnvSettings:
    """The training environment.

    Attributes:
      map: preset name or map file (see :func:`env.maps.load_map`).
      agents: agents per environment.
      task: ``mapd`` | ``lmapf`` | ``mapf``.
      episode_steps: fixed episode length (steps); episodes are truncated, not terminated, there.
      collision: ``stay`` | ``pogema_soft``.
      reward_mode: ``individual`` | ``global`` | ``partial``; reward_alpha: α of ``partial``.
      goal_reward: ``split`` | ``final``.
      fov: observation side m (odd).
    """

    map: str = "warehouse_small"
    agents: int = 8
    task: str = "mapd"
    episode_steps: int = 128
    collision: str = "stay"
    reward_mode: str = "individual"
    reward_alpha: float = 0.5
    goal_reward: str = "split"
    fov: int = 11


@dataclasses.dataclass(frozen=True)
class PPOSettings:
    """PPO as in MAT: per-agent clipped ratios with the joint advantage.

    Attributes:
      lr: Adam learning rate. max_grad_norm: global gradient-norm clip.
      gamma, gae_lambda: discount and GAE λ.
      clip: ratio clip ε. epochs: passes over each rollout. minibatches: splits of the B envs.
      value_coef: weight of the value loss (Huber, ``huber_delta``; MAT's choice).
      entropy_coef: entropy bonus weight.
    """

    lr: float = 5e-4
    max_grad_norm: float = 1.0
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 4
    minibatches: int = 2
    value_coef: float = 0.5
    huber_delta: float = 10.0
    entropy_coef: float = 0.01


@dataclasses.dataclass(frozen=True)
class LossSettings:
    """How RL and behaviour cloning mix.

    Attributes:
      rl_weight: weight of the PPO loss (0 = BC only).
      bc_weight: initial weight of the BC loss (0 = RL only).
      bc_weight_final: BC weight reached after ``bc_decay_iterations`` (linear schedule).
      bc_decay_iterations: length of the schedule (0 = constant ``bc_weight``).
      bc_source: ``visited`` (expert labels on the states the policy visits, DAgger-style),
        ``expert`` (an extra expert-driven rollout per iteration) or ``both``.
      order: decoding order: ``index`` | ``random`` (fresh per step) | ``priority`` (the
        expert's priority order).
    """

    rl_weight: float = 1.0
    bc_weight: float = 1.0
    bc_weight_final: float = 0.1
    bc_decay_iterations: int = 0
    bc_source: str = "visited"
    order: str = "index"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run.

    Attributes:
      seed: PRNG seed (same config + seed -> same metrics on the same machine).
      iterations: total iterations K.
      chunk: iterations per compiled ``lax.scan`` between host returns (logging, checkpoints).
      num_envs: B environments per rollout. rollout_steps: T steps per iteration.
      model: model preset (``tiny``, ``small``, ``paper``).
      checkpoint_every: iterations between checkpoints (rounded up to whole chunks).
      eval_episodes: greedy evaluation episodes after training (0: none).
      devices: data-parallel devices the environment batch is split over (1: no sharding,
        0: every device; see :mod:`separ_jax.parallel`). ``num_envs`` must be divisible by it.
    """

    seed: int = 0
    iterations: int = 120
    chunk: int = 5
    num_envs: int = 8
    rollout_steps: int = 32
    model: str = "tiny"
    checkpoint_every: int = 10
    eval_episodes: int = 16
    devices: int = 1
    env: EnvSettings = EnvSettings()
    ppo: PPOSettings = PPOSettings()
    loss: LossSettings = LossSettings()


CHOICES = {
    "env.task": ("mapd", "lmapf", "mapf"),
    "env.collision": ("stay", "pogema_soft"),
    "env.reward_mode": ("individual", "global", "partial"),
    "env.goal_reward": ("split", "final"),
    "loss.bc_source": ("visited", "expert", "both"),
    "loss.order": ("index", "random", "priority"),
    "model": ("tiny", "small", "paper"),
}
POSITIVE = {"iterations", "chunk", "num_envs", "rollout_steps", "checkpoint_every", "env.agents",
            "env.episode_steps", "ppo.epochs", "ppo.minibatches", "ppo.lr", "ppo.huber_delta"}
NON_NEGATIVE = {"eval_episodes", "devices", "ppo.max_grad_norm", "ppo.clip", "ppo.value_coef", "ppo.entropy_coef",
                "loss.rl_weight", "loss.bc_weight", "loss.bc_weight_final", "loss.bc_decay_iterations"}
UNIT = {"ppo.gamma", "ppo.gae_lambda", "env.reward_alpha"}

PRESETS: dict[str, dict[str, Any]] = {
    # The CPU demo (the defaults): MAPD with 8 agents on warehouse_small, tiny model, mixed RL + BC;
    # about 4.5 minutes on a 2-core CPU, greedy policy ~80% of the PIBT expert (benchmarks/learning.py).
    "demo": {},
    # A couple of iterations of everything, for checks (< 2 minutes).
    "smoke": {"env.map": "warehouse_tiny", "iterations": 2, "chunk": 1, "num_envs": 2, "rollout_steps": 8, "model": "tiny",
              "checkpoint_every": 1, "eval_episodes": 1, "env.episode_steps": 16, "env.agents": 4,
              "ppo.epochs": 1, "ppo.minibatches": 1},
    "bc_only": {"loss.rl_weight": 0.0, "loss.bc_weight": 1.0, "loss.bc_weight_final": 1.0},
    "rl_only": {"loss.rl_weight": 1.0, "loss.bc_weight": 0.0, "loss.bc_weight_final": 0.0},
}


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def flatten(config) -> dict[str, Any]:
    """``{"ppo.lr": 5e-4, ...}`` of a (nested) config dataclass."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in flatten(value).items()})
        else:
            out[f.name] = value
    return out


def _coerce(key: str, value: Any, kind: type) -> Any:
    if isinstance(value, str) and kind is not str:
        text = value.strip()
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                return text.lower() in ("true", "1")
            return kind(text) if kind is float else int(text)
        except ValueError:
            raise InputError(f"config: {key} must be {kind.__name__}, got {value!r}") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise InputError(f"config: {key} must be {kind.__name__}, got {value!r}")
    return value


def _validate(config: TrainConfig) -> None:
    flat = flatten(config)
    for key, options in CHOICES.items():
        if flat[key] not in options:
            raise InputError(f"config: {key} must be one of {', '.join(options)}, got {flat[key]!r}")
    for key in POSITIVE:
        if not flat[key] > 0:
            raise InputError(f"config: {key} must be positive, got {flat[key]}")
    for key in NON_NEGATIVE:
        if flat[key] < 0:
            raise InputError(f"config: {key} must be >= 0, got {flat[key]}")
    for key in UNIT:
        if not 0.0 <= flat[key] <= 1.0:
            raise InputError(f"config: {key} must be in [0, 1], got {flat[key]}")
    if config.env.fov % 2 == 0 or config.env.fov < 5:
        raise InputError(f"config: env.fov must be odd and >= 5, got {config.env.fov}")
    if config.num_envs % config.ppo.minibatches:
        raise InputError(f"config: num_envs ({config.num_envs}) must be divisible by ppo.minibatches ({config.ppo.minibatches})")
    if config.loss.rl_weight == 0 and config.loss.bc_weight == 0 and config.loss.bc_weight_final == 0:
        raise InputError("config: loss.rl_weight and loss.bc_weight are both 0: nothing to learn")


def apply_overrides(config: TrainConfig, overrides: dict[str, Any], source: str = "--set") -> TrainConfig:
    """A copy of ``config`` with dotted-key ``overrides`` applied and validated."""
    flat = flatten(config)
    changes: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        if key not in flat:
            near = difflib.get_close_matches(key, flat, n=1)
            hint = f" (did you mean {near[0]}?)" if near else ""
            raise InputError(f"{source}: unknown config key {key!r}{hint}")
        section, _, name = key.rpartition(".")
        owner = getattr(config, section) if section else config
        kind = typing.get_type_hints(type(owner))[name]
        changes.setdefault(section, {})[name] = _coerce(key, value, kind)
    top = dict(changes.pop("", {}))
    for section, values in changes.items():
        top[section] = dataclasses.replace(getattr(config, section), **values)
    out = dataclasses.replace(config, **top)
    _validate(out)
    return out


def parse_set(items: list[str]) -> dict[str, str]:
    """``["a.b=1", ...]`` -> ``{"a.b": "1"}``; a malformed item is an InputError."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(f"--set {item!r}: expected key=value")
        out[key.strip()] = value
    return out


def load_toml(path: str) -> dict[str, Any]:
    """A TOML config file flattened to dotted keys."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: malformed TOML ({e})") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None

    def walk(prefix, node):
        for k, v in node.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                yield from walk(key + ".", v)
            else:
                yield key, v

    return dict(walk("", data))


def resolve_config(preset: str = "demo", config_file: str | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Preset, then TOML file, then ``--set`` overrides (later wins)."""
    if preset not in PRESETS:
        raise InputError(f"--preset {preset!r}: unknown preset (one of {', '.join(PRESETS)})")
    config = apply_overrides(TrainConfig(), PRESETS[preset], source=f"preset {preset}")
    if config_file:
        config = apply_overrides(config, load_toml(config_file), source=config_file)
    if overrides:
        config = apply_overrides(config, parse_set(overrides))
    return config


def to_toml(config: TrainConfig) -> str:
    """The config as TOML (top-level scalars, then one table per section)."""

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        return repr(v)

    lines, tables = [], []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            tables.append((f.name, value))
        else:
            lines.append(f"{f.name} = {fmt(value)}")
    for name, value in tables:
        lines.append(f"\n[{name}]")
        lines += [f"{g.name} = {fmt(getattr(value, g.name))}" for g in dataclasses.fields(value)]
    return "\n".join(lines) + "\n"


def from_dict(flat: dict[str, Any]) -> TrainConfig:
    """Rebuild a config from :func:`flatten` output (e.g. a checkpoint's metadata)."""
    return apply_overrides(TrainConfig(), flat, source="checkpoint config")
