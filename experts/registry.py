"""The registry of planners: one table of every planner the project can run, by name.

A planner is a policy of the rollout engine (:class:`env.rollout.Policy`) that reads no
observation. Everything that lists planners reads this table: ``separ eval --policy``,
``separ render --policy``, the BC teacher ``loss.expert``, ``benchmarks/pogema_suite.py
--planner`` and the baselines of ``python -m benchmarks.paper``::

    from experts.registry import make_policy, planner_spec
    policy = make_policy("lacam", env)                  # the spec's budgets, for env's task
    spec = planner_spec("lacam")                        # tasks, teacher?, budgets
    teacher = make_teacher("pibt_swap", env)            # the same planner, labelling BC states

Adding a planner is one module that builds its policy, one :func:`register` call (here, for a
planner the project ships) and a test. A spec's ``build(env, **options)`` gets the spec's
``budgets`` overridden by the caller's options; :func:`make_teacher` adds ``teacher_options``
on top, so the settings of a planner used as a BC teacher also live in its one spec.

Importing this module imports no JAX: the builders import their planners when called, so the
CLI can list names without paying for JAX.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Sequence
from typing import Any, Callable, Mapping

from env.errors import InputError

TASKS = ("mapf", "lmapf", "mapd")
ALIASES = {"expert": "pibt"}  # the CLI's historical name of the PIBT expert


@dataclasses.dataclass(frozen=True)
class PlannerSpec:
    """What the project knows of one planner.

    Attributes:
      name: the registry key (``--policy NAME``, ``loss.expert = NAME``).
      build: ``build(env, **options) -> Policy`` for an :class:`env.environment.Environment`.
      tasks: the env tasks it supports (a subset of :data:`TASKS`).
      teacher: whether it can label visited states as a BC teacher (deterministic given the
        state and its own per-episode state, so labels mean one thing).
      budgets: default options of ``build`` (search budgets, replanning periods).
      teacher_options: options added over ``budgets`` when it labels (:func:`make_teacher`).
      needs_distances: it reads the env's distance tables (``Environment(distances=True)``).
      summary: one line for help texts.
    """

    name: str
    build: Callable[..., Any]
    tasks: tuple[str, ...] = TASKS
    teacher: bool = False
    budgets: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    teacher_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    needs_distances: bool = True
    summary: str = ""

    def __post_init__(self):
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks:
            raise ValueError(f"planner {self.name}: tasks must be a non-empty subset of {TASKS}, got {self.tasks}")
        object.__setattr__(self, "budgets", types.MappingProxyType(dict(self.budgets)))
        object.__setattr__(self, "teacher_options", types.MappingProxyType(dict(self.teacher_options)))


PLANNERS: dict[str, PlannerSpec] = {}


def register(spec: PlannerSpec, replace: bool = False) -> PlannerSpec:
    """Adds ``spec`` to the table (``replace=True`` to overwrite a name); returns it."""
    if not replace and spec.name in PLANNERS:
        raise ValueError(f"planner {spec.name!r} is registered already (pass replace=True)")
    if spec.name in ALIASES:
        raise ValueError(f"planner name {spec.name!r} is an alias of {ALIASES[spec.name]!r}")
    PLANNERS[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Removes planner ``name`` (tests that register a toy planner clean up with it)."""
    PLANNERS.pop(name, None)


def names(task: str | None = None, teacher: bool | None = None, aliases: bool = False) -> tuple[str, ...]:
    """Registered names, in registration order: those supporting ``task`` (any if None), that
    can (``teacher=True``) or cannot label, and with ``aliases`` the CLI aliases too."""
    out = [n for n, s in PLANNERS.items()
           if (task is None or task in s.tasks) and (teacher is None or s.teacher == teacher)]
    if aliases:
        out += [a for a, target in ALIASES.items() if target in out]
    return tuple(out)


class NameView(Sequence):
    """The registered names as a live sequence (``names(**filters)`` at each use), for argparse
    ``choices`` and config choices: a planner registered later is a valid choice."""

    def __init__(self, **filters):
        self._filters = filters

    def __getitem__(self, i):
        return names(**self._filters)[i]

    def __len__(self) -> int:
        return len(names(**self._filters))


def teacher_names() -> tuple[str, ...]:
    """The planners that can label states for behaviour cloning (``loss.expert`` values)."""
    return names(teacher=True)


def planner_spec(name: str) -> PlannerSpec:
    """The spec of ``name`` (or of an alias); InputError naming the registered planners."""
    spec = PLANNERS.get(ALIASES.get(name, name))
    if spec is None:
        raise InputError(f"planner {name!r}: not registered (registered: {', '.join(names(aliases=True))})")
    return spec


def check_task(name: str, task: str) -> PlannerSpec:
    """``name``'s spec if it supports ``task``, else one InputError line naming the planner,
    the task and the tasks it supports."""
    spec = planner_spec(name)
    if task not in spec.tasks:
        raise InputError(f"planner {name} does not support task {task} (it supports: {', '.join(spec.tasks)})")
    return spec


def check_teacher(name: str, task: str) -> PlannerSpec:
    """``name``'s spec if it can label states of ``task`` for behaviour cloning, else InputError."""
    spec = check_task(name, task)
    if not spec.teacher:
        raise InputError(f"planner {name} cannot label states as a BC teacher (teachers: {', '.join(teacher_names())})")
    return spec


def make_policy(name: str, env, **options) -> Any:
    """Planner ``name`` as a rollout policy for ``env`` (its task checked): ``spec.build(env,
    **{**spec.budgets, **options})``."""
    spec = check_task(name, env.config.task)
    return spec.build(env, **{**spec.budgets, **options})


def make_teacher(name: str, env, **options) -> Any:
    """Planner ``name`` as a BC teacher for ``env``: built with ``budgets``, then
    ``teacher_options``, then ``options``; InputError where it cannot label."""
    spec = check_teacher(name, env.config.task)
    return spec.build(env, **{**spec.budgets, **spec.teacher_options, **options})


# ------------------------------------------------------------------ the shipped planners
def _pibt(env, commit_order: bool = False):
    from experts.policies import PIBTPolicy

    return PIBTPolicy(env.num_agents, commit_order=commit_order)


def _pibt_swap(env):
    from experts.policies import PIBTSwapPolicy

    return PIBTSwapPolicy(env.num_agents)


def _pibt_guidance_graph(env, guidance: str | None = None, along: int = 1, against: int = 3, swap: bool = False):
    """PIBT (with ``swap``, PIBT with swap) on a guidance graph: the weights in file ``guidance``
    (:func:`experts.guidance.load`), else the crisscross design with costs ``along`` / ``against``."""
    import numpy as np

    from experts import guidance as graphs
    from experts.policies import GuidedPIBTPolicy

    weights = graphs.load(guidance, env.grid_map) if guidance else graphs.crisscross(env.grid_map, along, against)
    table = graphs.guided_distances(env.grid_map.obstacles, np.asarray(env.params.goal_cells), weights)
    return GuidedPIBTPolicy(env.num_agents, table, swap=swap)


def _random(env):
    from experts.policies import RandomPolicy

    return RandomPolicy(env.num_agents)


def _lacam(env, iterations: int, replan_every: int, max_length: int | None, horizon: str | int = "episode",
           replan_off_plan: bool = False, steps: int | None = None, restart_after: int = 10, bound: bool = True,
           planning: bool = True):
    """LaCAM as a policy. ``steps``: the episode length (default the env's); the plan buffer
    holds ``min(steps, max_length)`` steps (``max_length=None``: the episode); ``horizon``
    ``"episode"`` makes a one-shot search fit the episode where the buffer holds it, an int is
    used as it is. A one-shot (``mapf``) policy searches once; a labeller (``replan_off_plan``)
    replans off-plan states and retries a failed search every ``replan_every`` steps.
    ``restart_after``, ``bound``: :class:`experts.lacam.LaCAMConfig`'s; ``planning=False``:
    only follow plans put in by :meth:`experts.policies.LaCAMPolicy.with_plans`."""
    from experts.lacam import LaCAMConfig
    from experts.policies import LaCAMPolicy

    task = env.config.task
    steps = env.config.max_steps if steps is None else steps
    length = steps if max_length is None else min(steps, max_length)
    if horizon == "episode":
        horizon = steps if task == "mapf" and steps <= length else 0
    config = LaCAMConfig(max_nodes=iterations, max_iterations=iterations, max_length=length, horizon=int(horizon),
                         restart_after=restart_after, bound=bound)
    every = replan_every if (task != "mapf" or replan_off_plan) else 0
    return LaCAMPolicy(env.num_agents, config, replan_every=every, planning=planning, replan_off_plan=replan_off_plan)


register(PlannerSpec("pibt", _pibt, teacher=True, teacher_options={"commit_order": True},
                     summary="PIBT, the one-step priority planner (experts/pibt.py)"))
register(PlannerSpec("random", _random, needs_distances=False, summary="uniform over the five actions (a floor)"))
register(PlannerSpec("lacam", _lacam, tasks=("mapf", "lmapf"), teacher=True,
                     budgets={"iterations": 4096, "replan_every": 16, "max_length": 1024, "horizon": "episode"},
                     teacher_options={"iterations": 512, "max_length": None, "horizon": 0, "replan_off_plan": True},
                     summary="LaCAM, the complete configuration-space search (experts/lacam.py); PIBT where it "
                             "found no plan"))
register(PlannerSpec("pibt_swap", _pibt_swap, teacher=True,
                     summary="PIBT with lacam3's swap operation (experts/pibt_swap.py)"))
register(PlannerSpec("pibt_guidance_graph", _pibt_guidance_graph, teacher=True, needs_distances=False,
                     budgets={"guidance": None, "along": 1, "against": 3, "swap": False},
                     summary="PIBT on a guidance graph (experts/guidance.py; --guidance FILE, default crisscross lanes)"))
