"""The environment arguments shared by the commands that build an environment (demo, eval, render).

One declaration of ``--map --agents --steps --task --collision --seed`` (defaults per command),
whose choice lists are env/types.py's (``TASKS``, ``COLLISION_RULES``), one check of them, and
one way from the parsed arguments to an :class:`env.types.EnvConfig`::

    add_env_arguments(p, map_default="warehouse_small", agents_default=8, steps_default=32)
    ...
    config = env_config_from_args(args)          # EnvConfig(num_agents=args.agents, ...)

The choice lists are read from env/types.py only when argparse needs them (a value to check,
a help page to format): importing env.types imports jax (about 2 s), and every ``separ`` call
builds every command's parser, so ``separ --help`` and argument errors would otherwise wait for it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator, Sequence

MAP_HELP = "a warehouse preset name, a MovingAI .map file, a grid .txt file, FILE.yaml:NAME or a .npy array"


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


def add_env_arguments(parser: argparse.ArgumentParser, *, map_default: str | None = "warehouse_small",
                      agents_default: int | None = 8, steps_default: int | None = 256,
                      steps_help: str = "steps per episode",
                      seed_help: str = "PRNG seed of starts, goals, orders and random actions") -> None:
    """Declares ``--map --agents --steps --task --collision --seed`` on ``parser``.

    Args:
      map_default, agents_default, steps_default: the command's defaults; ``None`` makes the
        argument required.
      steps_help: what ``--steps`` counts for this command (e.g. ``steps to roll out``).
      seed_help: what ``--seed`` seeds for this command.
    Sets ``args.map`` (str), ``args.agents`` (int, N), ``args.steps`` (int, T), ``args.task``,
    ``args.collision`` (one of env/types.py's ``TASKS`` / ``COLLISION_RULES``) and ``args.seed``.
    """
    parser.add_argument("--map", default=map_default, required=map_default is None, metavar="MAP",
                        help=_default(MAP_HELP, map_default))
    parser.add_argument("--agents", type=int, default=agents_default, required=agents_default is None, metavar="N",
                        help=_default("agents per environment", agents_default))
    parser.add_argument("--steps", type=int, default=steps_default, required=steps_default is None, metavar="T",
                        help=_default(steps_help, steps_default))
    parser.add_argument("--task", choices=TASK_CHOICES, default="mapd", metavar="TASK",
                        help="task mode: %(choices)s (default: %(default)s)")
    parser.add_argument("--collision", choices=COLLISION_CHOICES, default="stay", metavar="RULE",
                        help="collision rule: %(choices)s (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help=_default(seed_help, 0))


def check_env_args(args: argparse.Namespace) -> None:
    """One-line :class:`env.errors.InputError` naming the flag for a non-positive ``--agents``/``--steps``.

    Cheap and map-free, so commands call it before loading a map or importing jax.
    """
    from env.errors import InputError

    for name in ("agents", "steps"):
        value = getattr(args, name)
        if value < 1:
            raise InputError(f"--{name}: must be a positive integer, got {value}")


def env_config_from_args(args: argparse.Namespace, **overrides):
    """The :class:`env.types.EnvConfig` of the arguments of :func:`add_env_arguments`.

    Args:
      args: parsed arguments (``agents`` -> ``num_agents``, ``steps`` -> ``max_steps``, ``task``,
        ``collision``); checked by :func:`check_env_args` first.
      overrides: further EnvConfig fields (e.g. ``order_rate=0.5``).
    Raises:
      InputError: a non-positive ``--agents``/``--steps`` or a value EnvConfig rejects.
    """
    from env.types import EnvConfig

    check_env_args(args)
    fields = {"num_agents": args.agents, "max_steps": args.steps, "task": args.task, "collision": args.collision}
    return EnvConfig(**{**fields, **overrides})
