"""The environment arguments shared by the commands that build an environment (demo, eval, render).

One declaration of ``--map --agents --steps --task --collision --seed --max-goal-cells``
(defaults per command), one check of them, and one way from the parsed arguments to an
:class:`env.types.EnvConfig`::

    add_env_arguments(p, map_default="warehouse_small", agents_default=8, steps_default=32)
    ...
    config = env_config_from_args(args)          # EnvConfig(num_agents=args.agents, ...)

Every count has a range (:data:`RANGES`), shown in its ``--help`` and checked before any map is
loaded or array allocated (:func:`check_count`: one line naming the flag, exit 2), so a typo
like ``--steps 99999999999`` is an error, not an overflow or a huge allocation. The choice
lists come from env/types.py (``TASKS``, ``COLLISION_RULES``) only when argparse needs them
(:class:`LazyChoices`): importing env.types imports jax, and every ``separ`` call builds every
command's parser, so ``separ --help`` would otherwise wait for it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator, Sequence

MAP_HELP = (
    "a warehouse preset name, a MovingAI .map file, a grid .txt file, FILE.yaml:NAME, a .npy array or "
    "generated:FAMILY[:SEED] (FAMILY mazes or random; env/mazegen.py)"
)


class LazyChoices(Sequence):
    """A sequence of names computed on first use (argparse ``choices`` or a ``%(name)s`` help value).

    Give it with a ``metavar`` when used as ``choices``: argparse formats the metavar of every
    argument when it is added, which would read the choices (and import jax) at once.
    """

    def __init__(self, load: Callable[[], Sequence[str]]):
        self._load = load
        self._values: tuple[str, ...] | None = None

    def _get(self) -> tuple[str, ...]:
        if self._values is None:
            self._values = tuple(self._load())
        return self._values

    def __getitem__(self, i):
        return self._get()[i]

    def __len__(self) -> int:
        return len(self._get())

    def __iter__(self) -> Iterator[str]:
        return iter(self._get())

    def __contains__(self, value) -> bool:
        return value in self._get()

    def __str__(self) -> str:  # as a %(name)s in a help string
        return ", ".join(self._get())

    def __repr__(self) -> str:
        return repr(self._get())


def _env_types():
    import env.types

    return env.types


TASK_CHOICES = LazyChoices(lambda: _env_types().TASKS)
COLLISION_CHOICES = LazyChoices(lambda: _env_types().COLLISION_RULES)


def _default(help_text: str, default) -> str:
    return help_text if default is None else help_text + " (default: %(default)s)"


RANGES: dict[str, tuple[int, int]] = {
    "agents": (1, 2**15),
    "steps": (1, 10**7),
    "seed": (0, 2**32 - 1),
    "episodes": (1, 4096),
    "batch": (1, 4096),
    "max_goal_cells": (0, 2**24),
}
"""The inclusive range of every count argument of every command, by flag name; they cover the
paper's experiments with room to spare. ``agents`` (the env further rejects more agents than
start cells); ``steps`` (evaluations stream in chunks, so memory does not grow with it; ``separ
render`` allows :data:`RENDER_STEPS_MAX`); ``seed`` (a PRNG key holds 32 bits of seed, larger
values would alias smaller ones); ``episodes`` / ``batch``: environments in parallel, with
agents x environments at most :data:`MAX_AGENT_SLOTS` (one float32 ``NUM_CHANNELS x 11 x 11``
observation per slot already takes gigabytes); ``max_goal_cells`` (0 = no limit)."""
RENDER_STEPS_MAX = 1000  # separ render keeps every state and every GIF frame in memory
MAX_AGENT_SLOTS = 2**20  # agents x parallel environments


def range_text(lo: int, hi: int) -> str:
    """``"lo..hi"``, the form every help text and error message uses."""
    return f"{lo}..{hi}"


def ranged_help(help_text: str, lo: int, hi: int, default=None) -> str:
    """``help_text`` with its range and (if any) default: ``"agents (1..32768; default: 8)"``."""
    tail = f"; default: {default}" if default is not None else ""
    return f"{help_text} ({range_text(lo, hi)}{tail})"


def check_count(flag: str, value, lo: int, hi: int, what: str = "an integer") -> int:
    """``value`` as an ``int`` if it is an integer in ``lo..hi``, else a one-line InputError.

    Args:
      flag: the option as the user typed it (``--steps``); value: the parsed value; lo, hi:
        the inclusive range; what: the noun of the message (``an odd integer``).
    """
    from env.errors import InputError

    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise InputError(f"{flag}: must be {what} in {range_text(lo, hi)}, got {value!r}")
    return value


def check_agent_slots(agents: int, envs: int, envs_flag: str) -> None:
    """One-line InputError where ``agents x envs`` exceeds :data:`MAX_AGENT_SLOTS`."""
    from env.errors import InputError

    if agents * envs > MAX_AGENT_SLOTS:
        raise InputError(f"--agents {agents} x {envs_flag} {envs} = {agents * envs} agent slots: at most "
                         f"{MAX_AGENT_SLOTS} (lower --agents or {envs_flag})")


def _env_config_has(field: str) -> bool:
    import dataclasses

    return any(f.name == field for f in dataclasses.fields(_env_types().EnvConfig))


def add_env_arguments(parser: argparse.ArgumentParser, *, map_default: str | None = "warehouse_small",
                      agents_default: int | None = 8, steps_default: int | None = 256,
                      steps_help: str = "steps per episode",
                      seed_help: str = "PRNG seed of starts, goals, orders and random actions",
                      steps_max: int = RANGES["steps"][1]) -> None:
    """Declares ``--map --agents --steps --task --collision --seed --max-goal-cells`` on ``parser``.

    Args:
      map_default, agents_default, steps_default: the command's defaults; ``None`` makes the
        argument required.
      steps_help: what ``--steps`` counts for this command (e.g. ``steps to roll out``).
      seed_help: what ``--seed`` seeds for this command.
      steps_max: the largest ``--steps`` (default 10^7; ``separ render`` keeps every frame).
    Sets ``args.map`` (str), ``args.agents`` (int, N), ``args.steps`` (int, T), ``args.task``,
    ``args.collision`` (one of env/types.py's ``TASKS`` / ``COLLISION_RULES``), ``args.seed``
    and ``args.max_goal_cells`` (int, 0 = no limit); ``args.steps_max`` records ``steps_max``
    for :func:`check_env_args`. The ranges are in :data:`RANGES` and in each help text.
    """
    parser.add_argument("--map", default=map_default, required=map_default is None, metavar="MAP",
                        help=_default(MAP_HELP, map_default))
    parser.add_argument("--agents", type=int, default=agents_default, required=agents_default is None, metavar="N",
                        help=ranged_help("agents per environment", *RANGES["agents"], agents_default))
    parser.add_argument("--steps", type=int, default=steps_default, required=steps_default is None, metavar="T",
                        help=ranged_help(steps_help, RANGES["steps"][0], steps_max, steps_default))
    parser.add_argument("--task", choices=TASK_CHOICES, default="mapd", metavar="TASK",
                        help="task mode: %(choices)s (default: %(default)s)")
    parser.add_argument("--collision", choices=COLLISION_CHOICES, default="stay", metavar="RULE",
                        help="collision rule: %(choices)s (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help=ranged_help(seed_help, *RANGES["seed"], 0))
    # Declared whatever env/types.py holds (reading EnvConfig here would import jax for every
    # parser); env_config_from_args passes it on only where EnvConfig has the field.
    parser.add_argument("--max-goal-cells", type=int, default=0, metavar="G",
                        help=ranged_help("mapf/lmapf with sampled goals: keep at most G goal cells, spread "
                                         "evenly over the map (the distance tables grow with G); 0 = every "
                                         "goal cell", *RANGES["max_goal_cells"], 0))
    parser.set_defaults(steps_max=steps_max)


def check_env_args(args: argparse.Namespace) -> None:
    """One-line :class:`env.errors.InputError` naming the flag and its range for an
    ``--agents``, ``--steps``, ``--seed`` or ``--max-goal-cells`` outside it (:data:`RANGES`).

    Cheap and map-free, so commands call it before loading a map or importing jax.
    """
    lo, hi = RANGES["steps"]
    check_count("--agents", args.agents, *RANGES["agents"])
    check_count("--steps", args.steps, lo, getattr(args, "steps_max", hi))
    check_count("--seed", getattr(args, "seed", 0), *RANGES["seed"])
    check_count("--max-goal-cells", getattr(args, "max_goal_cells", 0), *RANGES["max_goal_cells"])


def env_config_from_args(args: argparse.Namespace, **overrides):
    """The :class:`env.types.EnvConfig` of the arguments of :func:`add_env_arguments`.

    Args:
      args: parsed arguments (``agents`` -> ``num_agents``, ``steps`` -> ``max_steps``, ``task``,
        ``collision``, ``max_goal_cells``); checked by :func:`check_env_args` first.
      overrides: further EnvConfig fields (e.g. ``order_rate=0.5``).
    Raises:
      InputError: a count outside its range, a value EnvConfig rejects, or ``--max-goal-cells``
        > 0 where this EnvConfig has no ``max_goal_cells`` field.
    """
    from env.errors import InputError
    from env.types import EnvConfig

    check_env_args(args)
    fields = {"num_agents": args.agents, "max_steps": args.steps, "task": args.task, "collision": args.collision}
    max_goal_cells = getattr(args, "max_goal_cells", 0)
    if _env_config_has("max_goal_cells"):
        fields["max_goal_cells"] = max_goal_cells
    elif max_goal_cells:
        raise InputError("--max-goal-cells: this environment has no goal-set limit (EnvConfig.max_goal_cells)")
    return EnvConfig(**{**fields, **overrides})
