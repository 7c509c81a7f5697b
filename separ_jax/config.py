"""Training configuration: typed frozen dataclasses, named presets, TOML files and overrides.

One loader serves the CLI and the library: :func:`resolve_config` starts from a preset, applies
a TOML file (sections = the nested dataclasses), then ``key=value`` overrides with dotted keys
(``ppo.lr=3e-4``, ``env.num_agents=16``). Every field is read by the training code; unknown keys,
wrong types and bad values are one-line :class:`env.errors.InputError` messages naming the key;
every float value must be finite (``inf``, ``nan`` and TOML's overflowing ``1e400`` are refused
for every key, from every source: presets, TOML files, ``--set``, checkpoint metadata). A config
file must be UTF-8 TOML.
The resolved config is written to the run directory as TOML (:func:`to_toml`), and reloads to
the identical value.

The ``[env]`` section *is* the environment's own config: :class:`EnvSettings` inherits
:class:`env.types.EnvConfig`, so every EnvConfig field is a key ``env.FIELD`` (a field added to
EnvConfig becomes a key with no change here) and is validated by EnvConfig's own checks; the
training-only keys ``env.map`` and ``env.fov`` are added. ``config.env.env_config()`` is the
plain EnvConfig the training environment is built with. Old key names stay readable
(:data:`ALIASES`: ``env.agents`` -> ``env.num_agents``, ``env.episode_steps`` ->
``env.max_steps``) in ``--set``, TOML files and checkpoint metadata, so run directories written
before the rename still load and resume; :func:`flatten` and :func:`to_toml` write the new names.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from typing import Any

from env import mazegen
from env.errors import InputError
from env.types import COLLISION_RULES, GOAL_REWARDS, REWARD_MODES, TASKS, EnvConfig
from experts import registry
from separ_jax.model.config import DECODINGS, OBSERVATIONS
from separ_jax.model.config import PRESETS as MODEL_PRESETS


@dataclasses.dataclass(frozen=True)
class EnvSettings(EnvConfig):
    """The training environment: every :class:`env.types.EnvConfig` field plus the map and FOV.

    The inherited fields (``num_agents``, ``max_steps``, ``task``, ``collision``,
    ``reward_mode``, ``reward_alpha``, ``goal_reward``, ``step_penalty``,
    ``collision_penalty``, ``order_rate``, ``initial_orders``, ...) mean what EnvConfig's
    docstring says and are checked by its ``__post_init__``. Training defaults differ from
    EnvConfig's where noted below.

    Attributes:
      num_agents: agents per environment (training default 8, pinned here so the demo does not
        change if EnvConfig's default does).
      max_steps: fixed episode length in steps (training default 128); episodes are truncated,
        not terminated, there.
      map: preset name or map file (see :func:`env.map_specs.load_map`); training only.
        ``generated:FAMILY`` (``mazes``, ``random``; no seed) trains on a stream of generated
        maps, a fresh one every chunk, seeded by ``seed`` and the chunk's first iteration
        (:mod:`env.mazegen`, :mod:`separ_jax.train`); ``generated:FAMILY:SEED`` is one such map.
        Generated maps have no pickup or drop-off cells: use ``task`` ``lmapf`` or ``mapf``.
      fov: observation side m (odd, >= 5); training only (the observer's, not the env's).
    """

    num_agents: int = 8
    max_steps: int = 128
    map: str = "warehouse_small"
    fov: int = 11

    def env_config(self) -> EnvConfig:
        """The plain :class:`EnvConfig` of these settings (every EnvConfig field, no map/fov).

        Build the training and evaluation environments from this, not from ``self``: an
        EnvSettings is a different (hashable) value, so it would compile separately and carry
        keys the environment does not know.
        """
        return EnvConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(EnvConfig)})


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """The network: a size preset plus the decoder features beyond plain MAT (SPEC §5).

    Attributes:
      preset: size preset (``tiny``, ``small``, ``paper``; :mod:`separ_jax.model.config`).
      bind: bound predecessor tokens (the decoder knows who its predecessors are and where they
        go; :mod:`separ_jax.model.geometry`). False = the paper's plain MAT decoder.
      shield: the decoding shield (no move into an obstacle, into a predecessor's claimed
        cell, or swapping with a predecessor; a pushed agent moves if it can).
      remat: recompute the feature extractor's CNN in the backward pass instead of keeping its
        activations (``jax.checkpoint``): the same numbers, about 25% more update time, and the
        update's CNN memory drops to the observations alone (``separ model-info``'s
        ``train_memory_gb``). For large N.
      decoding: how acting decodes (:attr:`separ_jax.model.config.ModelConfig.decoding`):
        ``jacobi`` (the default: fixed-point iteration of whole teacher-forced passes, started
        from PIBT's plan when the step has one; 2-4 passes at 128 agents) or ``scan`` (one
        cached decoder step per agent). The same actions either way, only the cost differs:
        the demo's whole training iteration at 64 agents is ~1.5x faster with ``jacobi`` on CPU
        (benchmarks/RESULTS.md "Speed and memory, part 4"). A run written before this key
        existed resumes with today's default: its actions do not depend on it.
      observation: the planes the network reads (:attr:`separ_jax.model.config.ModelConfig.observation`):
        ``full`` (SPEC §3.6's NUM_CHANNELS planes, env.observation) or ``follower`` (obstacles, other agents, the own shortest
        path: the SePar-Follower ablation; preset ``follower`` trains it by RL alone).
    """

    preset: str = "tiny"
    bind: bool = True
    shield: bool = True
    remat: bool = False
    decoding: str = "jacobi"
    observation: str = "full"

    def model_config(self, fov: int):
        """The :class:`separ_jax.model.config.ModelConfig` these settings build (``fov``: m)."""
        from separ_jax.model.config import make_config

        return make_config(self.preset, fov=fov, bind=self.bind, shield=self.shield, remat=self.remat,
                           decoding=self.decoding, observation=self.observation)


@dataclasses.dataclass(frozen=True)
class PPOSettings:
    """PPO as in MAT's reference trainer: per-agent clipped ratios, each weighted by its agent's
    own advantage (``loss.advantage``).

    Attributes:
      lr: Adam learning rate. max_grad_norm: global gradient-norm clip.
      gamma, gae_lambda: discount and GAE λ.
      clip: ratio clip ε. epochs: passes over each rollout (2: on the demo the same final
        fraction of the expert as 4 at half the update's cost, benchmarks/RESULTS.md "Speed and
        memory, part 3"). minibatches: splits of the B envs.
      value_coef: weight of the value loss (Huber, ``huber_delta``; MAT's choice).
      entropy_coef: entropy bonus weight.
      value_norm: normalise the value targets with running statistics of the returns
        (:func:`separ_jax.losses.update_value_stats`): the value head predicts standardised
        returns, so the value loss scale does not grow with the reward scale or with N (the
        ``partial`` reward mode sums N - 1 rewards). Values are de-normalised for GAE.
    """

    lr: float = 5e-4
    max_grad_norm: float = 1.0
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 2
    minibatches: int = 2
    value_coef: float = 0.5
    huber_delta: float = 10.0
    entropy_coef: float = 0.01
    value_norm: bool = True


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
        expert's priority order) | ``commit`` (the order in which PIBT fixed each agent's
        move in this state, so that each BC label follows from the decisions before it).
      advantage: ``per_agent`` (SPEC §6: agent i's ratio weighted by the GAE of its own reward
        under ``env.reward_mode`` with its own value, normalised over the batch) or ``joint``
        (the mean over agents of those advantages, every agent weighted by the team's).
      expert: the BC teacher, any planner of :mod:`experts.registry` that can label states for
        ``env.task`` (:func:`experts.registry.teacher_names`: ``pibt``, ``pibt_swap``, ``lacam``
        for mapf/lmapf; its labelling budgets are the registry's), labelling every visited
        state (:class:`separ_jax.policy.Labelled`). The decoding order ``commit`` stays PIBT's.
    """

    rl_weight: float = 1.0
    bc_weight: float = 1.0
    bc_weight_final: float = 0.1
    bc_decay_iterations: int = 0
    bc_source: str = "visited"
    order: str = "commit"
    advantage: str = "per_agent"
    expert: str = "pibt"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run.

    Attributes:
      seed: PRNG seed (same config + seed -> same metrics on the same machine).
      iterations: total iterations K.
      chunk: iterations per compiled ``lax.scan`` between host returns (logging, checkpoints).
      num_envs: B environments per rollout. rollout_steps: T steps per iteration.
      model: the network (:class:`ModelSettings`; ``model = "tiny"`` still names the preset).
      checkpoint_every: iterations between checkpoints (rounded up to whole chunks).
      eval_episodes: greedy evaluation episodes after training (0: none).
      devices: data-parallel devices the environment batch is split over (1: no sharding,
        0: every device; see :mod:`separ_jax.parallel`). ``num_envs`` must be divisible by it.
      init_from: a trained policy whose network starts this run ("" = a fresh initialisation):
        a run directory, a checkpoint or policy file, or ``pretrained:NAME``. Its model
        (``model.*`` and ``env.fov``) must equal this run's; the parameters and the value
        normaliser's moments are taken, the optimiser, environments and key start fresh. For a
        curriculum (train at 32 agents, then from that policy at 128). Read at the start of a
        fresh run only (a resumed run continues its own checkpoint).
    """

    seed: int = 0
    iterations: int = 60
    chunk: int = 5
    num_envs: int = 8
    rollout_steps: int = 32
    checkpoint_every: int = 10
    eval_episodes: int = 16
    devices: int = 1
    init_from: str = ""
    env: EnvSettings = EnvSettings()
    model: ModelSettings = ModelSettings()
    ppo: PPOSettings = PPOSettings()
    loss: LossSettings = LossSettings()


# Decoding orders of the policy (separ_jax.policy.ORDERS holds the same names; the config keeps
# its own copy so that reading a config does not import the model and the expert).
ORDERS = ("index", "random", "priority", "commit")
BC_SOURCES = ("visited", "expert", "both")
ADVANTAGES = ("per_agent", "joint")
EXPERTS = registry.NameView(teacher=True)  # the BC teachers of experts.registry, read at each use

# Choice-valued keys. The env's lists are env/types.py's (EnvConfig also checks them itself);
# the model presets are the model's own.
CHOICES = {
    "env.task": TASKS,
    "env.collision": COLLISION_RULES,
    "env.reward_mode": REWARD_MODES,
    "env.goal_reward": GOAL_REWARDS,
    "loss.bc_source": BC_SOURCES,
    "loss.order": ORDERS,
    "loss.advantage": ADVANTAGES,
    "loss.expert": EXPERTS,
    "model.preset": tuple(MODEL_PRESETS),
    "model.decoding": DECODINGS,
    "model.observation": OBSERVATIONS,
}
# Range checks of the training keys; ``env.*`` values are checked by EnvConfig.__post_init__.
POSITIVE = {"iterations", "chunk", "num_envs", "rollout_steps", "checkpoint_every",
            "ppo.epochs", "ppo.minibatches", "ppo.lr", "ppo.huber_delta"}
NON_NEGATIVE = {"eval_episodes", "devices", "ppo.max_grad_norm", "ppo.clip", "ppo.value_coef", "ppo.entropy_coef",
                "loss.rl_weight", "loss.bc_weight", "loss.bc_weight_final", "loss.bc_decay_iterations"}
UNIT = {"ppo.gamma", "ppo.gae_lambda"}

# Old key -> current key. Accepted wherever a config is read (--set, TOML files, checkpoint
# metadata), so run directories written before EnvSettings became EnvConfig still load and
# resume; nothing writes the old names.
ALIASES = {
    "env.agents": "env.num_agents",
    "env.episode_steps": "env.max_steps",
    "model": "model.preset",
}

# What a key absent from an older run's config meant then (the behaviour before the key
# existed), for :func:`from_dict`: a run directory or checkpoint written before these keys
# resumes exactly as it was trained, whatever today's defaults are.
LEGACY_VALUES = {
    "model.bind": False,
    "model.shield": False,
    "loss.advantage": "joint",
    "ppo.value_norm": False,
}

PRESETS: dict[str, dict[str, Any]] = {
    # The CPU demo (the defaults): MAPD with 8 agents on warehouse_small, tiny model, mixed RL + BC,
    # bound tokens + shield + per-agent credit + PIBT's commit order: greedy policy 96-99% of the
    # PIBT expert (benchmarks/learning.py; RESULTS.md "Coordination").
    "demo": {},
    # A couple of iterations of everything, for checks (< 2 minutes).
    "smoke": {"env.map": "warehouse_tiny", "iterations": 2, "chunk": 1, "num_envs": 2, "rollout_steps": 8, "model": "tiny",
              "checkpoint_every": 1, "eval_episodes": 1, "env.max_steps": 16, "env.num_agents": 4,
              "ppo.epochs": 1, "ppo.minibatches": 1},
    "bc_only": {"loss.rl_weight": 0.0, "loss.bc_weight": 1.0, "loss.bc_weight_final": 1.0},
    "rl_only": {"loss.rl_weight": 1.0, "loss.bc_weight": 0.0, "loss.bc_weight_final": 0.0},
    # The paper's SePar-Follower: SePar's network on Follower's observation, trained by RL alone.
    "follower": {"model.observation": "follower", "loss.rl_weight": 1.0, "loss.bc_weight": 0.0,
                 "loss.bc_weight_final": 0.0},
}


def flatten(config) -> dict[str, Any]:
    """``{"ppo.lr": 5e-4, "env.num_agents": 8, ...}`` of a (nested) config dataclass (current key names)."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in flatten(value).items()})
        else:
            out[f.name] = value
    return out


def _value_type(kind: Any) -> Any:
    """The type a value of annotation ``kind`` is coerced to (``X | None`` -> ``X``)."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return kind


def _coerce(key: str, value: Any, kind: Any) -> Any:
    kind = _value_type(kind)
    if not isinstance(kind, type):  # a field type this loader has no rule for: passed through
        return value
    if isinstance(value, str) and kind is not str:
        text = value.strip()
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                return text.lower() in ("true", "1")
            parsed = float(text) if kind is float else int(text)
        except ValueError:
            raise InputError(f"config: {key} must be {kind.__name__}, got {value!r}") from None
        return _finite(key, parsed)  # outside the try: InputError is a ValueError
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:  # an int too large for a float (10**400) is as infinite as 1e400
            raise InputError(f"config: {key} must be a finite float, got an integer too large for a float") from None
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise InputError(f"config: {key} must be {kind.__name__}, got {value!r}")
    return _finite(key, value)


def _finite(key: str, value: Any) -> Any:
    # No config value means anything as inf or nan: a range check alone would pass inf
    # (``inf > 0``) and turn nan into a confusing "must be positive"; training would then
    # produce non-finite updates at once. One check here covers every float key, env.* included.
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"config: {key} must be a finite float, got {value}")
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
    try:
        registry.check_teacher(config.loss.expert, config.env.task)
    except InputError as e:
        raise InputError(f"config: loss.expert = {config.loss.expert}: {e}") from None
    if config.env.map.startswith(mazegen.PREFIX):  # a generated map or stream: its grammar, no I/O
        try:
            mazegen.parse_spec(config.env.map)
        except InputError as e:
            raise InputError(f"config: env.map: {e}") from None


def _env_error(error: InputError) -> InputError:
    """EnvConfig's own message (``env config: FIELD ...``) restated with the key ``env.FIELD``."""
    message = str(error).removeprefix("env config: ")
    field = message.split(" ", 1)[0]
    if field in {f.name for f in dataclasses.fields(EnvSettings)}:
        return InputError(f"config: env.{message}")
    return InputError(f"config: env: {message}")


def apply_overrides(config: TrainConfig, overrides: dict[str, Any], source: str = "--set") -> TrainConfig:
    """A copy of ``config`` with dotted-key ``overrides`` applied and validated.

    Keys are the :func:`flatten` names or an old name of :data:`ALIASES`; when one key is given
    twice (e.g. under its old and its new name) the later one wins, as with repeated ``--set``.
    """
    flat = flatten(config)
    changes: dict[str, dict[str, Any]] = {}
    for given, value in overrides.items():
        key = ALIASES.get(given, given)
        if key not in flat:
            near = difflib.get_close_matches(given, [*flat, *ALIASES], n=1)
            hint = f" (did you mean {ALIASES.get(near[0], near[0])}?)" if near else ""
            raise InputError(f"{source}: unknown config key {given!r}{hint}")
        section, _, name = key.rpartition(".")
        owner = getattr(config, section) if section else config
        kind = typing.get_type_hints(type(owner))[name]
        label = key if given == key else f"{key} (given as {given})"
        changes.setdefault(section, {})[name] = _coerce(label, value, kind)
    top = dict(changes.pop("", {}))
    for section, values in changes.items():
        try:
            top[section] = dataclasses.replace(getattr(config, section), **values)
        except InputError as e:  # EnvConfig.__post_init__ checks the env keys
            if section != "env":
                raise
            raise _env_error(e) from None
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
    """A TOML config file flattened to dotted keys.

    A missing, unreadable, non-UTF-8 or malformed file is a one-line InputError naming it.
    """
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: malformed TOML ({e})") from None
    except UnicodeDecodeError as e:  # tomllib decodes the bytes itself; TOML is UTF-8 only
        raise InputError(f"{path}: not a UTF-8 text file (TOML must be UTF-8; bad byte at offset {e.start})") from None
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
    """The config as TOML (top-level scalars, then one table per section; current key names)."""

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
    """Rebuild a config from :func:`flatten` output (e.g. a checkpoint's metadata).

    Metadata written before the env keys were renamed (``env.agents``, ``env.episode_steps``,
    ``model``) reads through :data:`ALIASES`; keys it lacks take the value they stood for when
    it was written (:data:`LEGACY_VALUES`), or else their defaults.
    """
    given = {ALIASES.get(k, k) for k in flat}
    legacy = {k: v for k, v in LEGACY_VALUES.items() if k not in given}
    return apply_overrides(TrainConfig(), {**legacy, **flat}, source="checkpoint config")
