"""What the paper's experiments share: trained policies by spec, evaluation on common instances,
the published anchors, checks of counts, Markdown tables and the output files.

Pure helpers (no printing); the experiments and :mod:`benchmarks.paper.cli` call them.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Callable, Optional

from env.errors import InputError

BENCHMARKS = pathlib.Path(__file__).resolve().parents[1]
REPO = BENCHMARKS.parent
SHARED = REPO.parent / "shared"
ANCHORS = SHARED / "anchors" / "pogema_published.csv"
DEFAULT_OUT = BENCHMARKS / "paper"

STEPS_RANGE = (1, 10**7)  # separ_jax.commands.env_args.RANGES
AGENTS_RANGE = (1, 2**15)
EPISODES_RANGE = (1, 4096)
SEED_RANGE = (0, 2**32 - 1)


def machine() -> dict:
    """The machine facts every benchmark records (:func:`benchmarks.machine_info.machine`)."""
    from benchmarks.machine_info import machine as facts

    return facts()


# ----------------------------------------------------------------------------- checks
def pick(value, default):
    """``value`` where the flag was given (not ``None``), else ``default`` (``--quick`` or full)."""
    return default if value is None else value


def check_counts(flag: str, values, lo: int, hi: int) -> list[int]:
    """``values`` (an int or a list) as a list of ints in ``lo..hi``, else one InputError line."""
    from separ_jax.commands.env_args import check_count

    values = list(values) if isinstance(values, (list, tuple)) else [values]
    if not values:
        raise InputError(f"{flag}: needs at least one value")
    return [check_count(flag, v, lo, hi) for v in values]


def add_episode_arguments(p, full: dict, quick: dict, steps_note: str = "") -> None:
    """``--maps --agents --steps --episodes`` of an experiment over maps x agent counts, their
    help naming the full and the ``--quick`` defaults (``full`` / ``quick``: the experiment's
    ``FULL`` / ``QUICK``)."""
    p.add_argument("--maps", nargs="+", metavar="MAP",
                   help=f"maps (default {' '.join(full['maps'])}; --quick {' '.join(quick['maps'])})")
    p.add_argument("--agents", type=int, nargs="+", metavar="N",
                   help=f"agent counts (default {full['agents']}; --quick {quick['agents']})")
    p.add_argument("--steps", type=int, metavar="T",
                   help=f"steps per episode (default {full['steps']}; --quick {quick['steps']}{steps_note})")
    p.add_argument("--episodes", type=int, metavar="B",
                   help=f"instances per (map, N) (default {full['episodes']}; --quick {quick['episodes']})")


def episode_settings(args, full: dict, quick: dict) -> dict:
    """``maps, agents, steps, episodes, seed`` from the flags of :func:`add_episode_arguments`
    (the ``--quick`` or full default where a flag is absent), checked (one InputError line)."""
    base = quick if args.quick else full
    return {"maps": list(dict.fromkeys(pick(args.maps, base["maps"]))),
            "agents": check_counts("--agents", pick(args.agents, base["agents"]), *AGENTS_RANGE),
            "steps": check_counts("--steps", pick(args.steps, base["steps"]), *STEPS_RANGE)[0],
            "episodes": check_counts("--episodes", pick(args.episodes, base["episodes"]), *EPISODES_RANGE)[0],
            "seed": check_counts("--seed", args.seed, *SEED_RANGE)[0]}


# ----------------------------------------------------------------------------- policies
@dataclasses.dataclass(frozen=True, eq=False)
class TrainedPolicy:
    """A trained SePar network: where it came from, its training config and its parameters.

    Attributes:
      spec: what the user gave (a run directory, a checkpoint or policy file, ``pretrained:NAME``).
      config: its :class:`separ_jax.config.TrainConfig` (``devices = 1``).
      params: the network parameters (a pytree; any N: the transformer takes any agent count).
    """

    spec: str
    config: object
    params: object

    def describe(self) -> dict:
        """JSON facts of the policy: spec, training map / agents / task, model and decoding order."""
        c = self.config
        return {"spec": self.spec, "trained_map": c.env.map, "trained_agents": c.env.num_agents,
                "trained_task": c.env.task, "preset": c.model.preset, "bind": c.model.bind,
                "shield": c.model.shield, "fov": c.env.fov, "order": c.loss.order, "iterations": c.iterations}

    def with_shield(self, shield: bool) -> "TrainedPolicy":
        """The same network decoding with the shield on or off (a mask only: no parameters)."""
        model = dataclasses.replace(self.config.model, shield=shield)
        return TrainedPolicy(self.spec, dataclasses.replace(self.config, model=model), self.params)


def load_trained(spec: str, flag: str = "--checkpoint", cache: Optional[dict] = None) -> TrainedPolicy:
    """``spec`` loaded by :func:`separ_jax.policy_io.load_policy` (cached in ``cache`` by spec).

    Raises:
      InputError: one line naming ``flag`` and the spec (missing file, unknown pretrained name...).
    """
    if cache is not None and spec in cache:
        return cache[spec]
    from separ_jax.policy_io import load_policy

    try:
        config, params = load_policy(spec)
    except InputError as e:
        message = str(e)
        if not message.startswith(flag):
            message = f"{flag} {message}" if message.startswith(spec) else f"{flag} {spec}: {message}"
        raise InputError(message) from None
    policy = TrainedPolicy(spec, config, params)
    if cache is not None:
        cache[spec] = policy
    return policy


def split_assignment(value: str, names) -> tuple[Optional[str], str]:
    """``"NAME=SPEC"`` -> ``(NAME, SPEC)`` where NAME is one of ``names``; anything else
    (a spec that happens to hold ``=``) -> ``(None, value)``."""
    head, sep, tail = value.partition("=")
    if sep and head in names:
        return head, tail
    return None, value


def checkpoint_specs(values: list[str], targets, defaults: dict[str, str],
                     flag: str = "--checkpoint") -> dict[str, str]:
    """The spec of each target (a map or a benchmark set) from ``--checkpoint [TARGET=]SPEC`` values.

    A bare ``SPEC`` applies to every target, ``TARGET=SPEC`` to one (the later wins);
    targets not named keep their ``defaults``. Raises InputError on an empty spec.
    """
    specs = dict(defaults)
    for value in values or []:
        target, spec = split_assignment(value, targets)
        if not spec:
            raise InputError(f"{flag} {value!r}: empty checkpoint spec (a run directory, a file or pretrained:NAME)")
        for t in ([target] if target else targets):
            specs[t] = spec
    return specs


def named_specs(values: list[str], flag: str = "--policy") -> dict[str, str]:
    """``NAME=SPEC`` values as ``{NAME: SPEC}`` (NAME: letters, digits, ``_``, ``-``)."""
    out = {}
    for value in values or []:
        name, sep, spec = value.partition("=")
        if not sep or not name or not spec or not all(ch.isalnum() or ch in "_-" for ch in name):
            raise InputError(f"{flag} {value!r}: expected NAME=SPEC (e.g. rl_only=runs/rl)")
        out[name] = spec
    return out


# ----------------------------------------------------------------------------- evaluation
def mean_metrics(metrics: dict) -> dict:
    """Means over episodes of :meth:`env.environment.Environment.metrics` (``[B]`` per name),
    plus ``throughput_std`` (population std over the B episodes) and ``episodes``."""
    import numpy as np

    out = {k: float(np.mean(np.asarray(v, np.float64))) for k, v in metrics.items()}
    tp = np.asarray(metrics["throughput"], np.float64)
    out["throughput_std"] = float(tp.std())
    out["episodes"] = int(tp.shape[0])
    return out


def evaluate_on(env, runs: dict[str, Callable], keys, log: Callable = lambda *_: None) -> dict[str, dict]:
    """Every run of ``runs`` on the instances of ``keys [B]`` (one episode each):
    ``{name: metrics means + wall_s}``.

    ``runs``: ``{name: fn(keys) -> metrics [B]}`` (see :func:`separ_runner`, :func:`planner_runner`);
    all face the same starts, goals and order streams (:func:`env.rollout.reset_episodes`).
    ``wall_s``: seconds of the run, compile included (one call each).
    """
    import jax

    out = {}
    for name, run in runs.items():
        t0 = time.perf_counter()
        metrics = jax.device_get(run(keys))
        out[name] = mean_metrics(metrics) | {"wall_s": time.perf_counter() - t0}
        log(f"    {name:24s} throughput {out[name]['throughput']:.4f} goals/step ({out[name]['wall_s']:.1f} s)")
    return out


def separ_runner(policy: TrainedPolicy, env, greedy: bool = True) -> Callable:
    """``fn(keys [B]) -> metrics [B]`` of the trained network on ``env`` (greedy or sampled),
    through :func:`env.rollout.make_evaluation` (any N, any map)."""
    from env.observation import make_observation_tables
    from env.rollout import make_evaluation
    from separ_jax.evaluate import separ_policy

    tables = make_observation_tables(env)
    run = make_evaluation(env, separ_policy(policy.config, env, "greedy" if greedy else "sample"))
    return lambda keys: run(policy.params, env.params, tables, keys)[0]


def planner_runner(name: str, env) -> Callable:
    """``fn(keys [B]) -> metrics [B]`` of planner ``name`` of :mod:`experts.registry` (``pibt``,
    ``pibt_swap``, ...) on ``env``: :func:`env.rollout.make_evaluation` of its policy."""
    from env.rollout import make_evaluation
    from experts.registry import make_policy

    run = make_evaluation(env, make_policy(name, env))
    return lambda keys: run(None, env.params, None, keys)[0]


def mapd_env(policy: TrainedPolicy, map_name: str, agents: int, steps: int, grid_cache: Optional[dict] = None):
    """The MAPD :class:`env.environment.Environment` of ``map_name`` with N = ``agents`` and
    T = ``steps``, the other env settings the policy's training ones (as ``separ eval
    --checkpoint`` builds it, :func:`separ_jax.evaluate.compare_with_expert`)."""
    from env.environment import Environment
    from env.map_specs import load_map

    if grid_cache is not None and map_name in grid_cache:
        grid = grid_cache[map_name]
    else:
        grid = load_map(map_name)
        if grid_cache is not None:
            grid_cache[map_name] = grid
    cfg = dataclasses.replace(policy.config.env.env_config(), num_agents=agents, max_steps=steps, task="mapd")
    return Environment(grid, cfg)


def ratio(a: Optional[float], b: Optional[float]) -> Optional[float]:
    """``a / b``, or ``None`` when either is missing or ``b`` is 0."""
    if a is None or b is None or b == 0 or not math.isfinite(b):
        return None
    return a / b


# ----------------------------------------------------------------------------- anchors
def read_anchors(path=None, map_set: Optional[str] = None, task: Optional[str] = None,
                 metric: Optional[str] = None) -> list[dict]:
    """Rows of the published-results csv (``../shared/anchors/pogema_published.csv``), filtered.

    Each row: ``map_set, task`` (``lifelong``/``one-shot``), ``metric`` (``avg_throughput`` goals
    per step, ``success_rate`` fraction), ``episode_steps`` (int), ``agents`` (int), ``method``,
    ``value`` (float) and ``source`` (where it was published).

    Raises:
      InputError: the file is missing or not that csv.
    """
    path = pathlib.Path(path or ANCHORS)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise InputError(f"--anchors {path}: cannot read it ({e.strerror})") from None
    need = {"map_set", "task", "metric", "episode_steps", "agents", "method", "value", "source"}
    if not rows or not need <= set(rows[0]):
        raise InputError(f"--anchors {path}: not the anchors csv (columns {', '.join(sorted(need))})")
    out = []
    for i, r in enumerate(rows, start=2):
        try:
            row = dict(r, episode_steps=int(r["episode_steps"]), agents=int(r["agents"]), value=float(r["value"]))
        except (TypeError, ValueError):
            raise InputError(f"--anchors {path}:{i}: agents, episode_steps and value must be numbers") from None
        if (map_set is None or row["map_set"] == map_set) and (task is None or row["task"] == task) \
                and (metric is None or row["metric"] == metric):
            out.append(row)
    return out


def anchor_series(rows: list[dict]) -> list[dict]:
    """Anchor rows grouped per (method, source): ``[{"method", "source", "label", "agents": [N],
    "values": [v]}]`` sorted by N; ``label`` = ``"METHOD (SOURCE)"``, as plots and tables show it."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["source"]), []).append(r)
    out = []
    for (method, source), rs in groups.items():
        rs = sorted(rs, key=lambda r: r["agents"])
        out.append({"method": method, "source": source, "label": f"{method} ({source})",
                    "agents": [r["agents"] for r in rs], "values": [r["value"] for r in rs]})
    return out


# ----------------------------------------------------------------------------- output
def fmt(x, digits: int = 3) -> str:
    """A table cell: ``-`` for None, a float with ``digits`` decimals, anything else as str."""
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def md_table(headers: list[str], rows: list[list]) -> str:
    """A Markdown table (cells through :func:`fmt`)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def check_out_dir(out: str) -> pathlib.Path:
    """``--out DIR`` as a path that exists or can be created and is writable (InputError otherwise).
    Creates nothing."""
    path = pathlib.Path(out).absolute()
    if path.exists() and not path.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"--out {out}: cannot create it: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: {probe} is not writable (permission denied)")
    return path


def write_text(path: pathlib.Path, text: str) -> None:
    """``text`` to ``path`` atomically (:func:`separ_jax.checkpoint.atomic_write_text`)."""
    from separ_jax.checkpoint import atomic_write_text

    atomic_write_text(str(path), text)


def to_json(result: dict) -> str:
    """The result as JSON text (non-finite floats as null, so every reader can parse it)."""
    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(result), indent=1)
