"""A readable, slow Python/numpy PIBT: the reference of the jittable :mod:`experts.pibt`, which
the tests pin the planner to and the benchmarks time it against.

Written from the algorithm (Kei18/pypibt ``funcPIBT``) and the rules in the docstring of
``experts/pibt.py``, independently of the JAX code: the recursion is real recursion, the
priorities come from Python's ``sorted`` on tuples, candidates from per-agent Python lists.
For identical inputs both must return identical joint actions, and the same commit order (the
order of the agents' final assignments in the recursion: each agent's last write of ``q_to``).

    actions = plan_reference(params, state, expert_state)   # [N] int, env encoding
    actions, commit_order = plan_with_order_reference(params, state, expert_state, tiebreak="rotation")

``params``/``state``/``expert_state`` may be JAX or numpy containers; everything is converted to
numpy once. ``benchmarks/expert_throughput.py`` times it as the numpy baseline.
"""

from __future__ import annotations

import sys

import numpy as np

# Same encoding as env.types (UP = row - 1); repeated here on purpose so that a change of the
# encoding on one side shows up as a test failure.
_DELTAS = ((0, 0), (0, -1), (0, 1), (-1, 0), (1, 0))
_NOOP = 0


class ReferencePIBT:
    """PIBT over one map: build it once from the map constants, then :meth:`step` per state.

    ``tiebreak`` orders equally good moves as :func:`experts.pibt.plan`'s argument of that name:
    ``"path"`` (default) or ``"rotation"``.
    """

    def __init__(self, obstacles, distances, goal_cells, cell_goal, tiebreak: str = "path"):
        if tiebreak not in ("path", "rotation"):
            raise ValueError(f"unknown tiebreak {tiebreak!r}")
        self.tiebreak_rule = tiebreak
        self.obstacles = np.asarray(obstacles, bool)
        self.h, self.w = self.obstacles.shape
        self.distances = np.asarray(distances)
        self.goal_cells = np.asarray(goal_cells)
        self.cell_goal = np.asarray(cell_goal)

    @classmethod
    def from_params(cls, params, tiebreak: str = "path") -> "ReferencePIBT":
        return cls(np.asarray(params.obstacles), np.asarray(params.distances),
                   np.asarray(params.goal_cells), np.asarray(params.cell_goal), tiebreak)

    def _load(self, positions, goals, phases, steps_since_goal, time, tiebreak) -> None:
        self.pos = [tuple(int(x) for x in p) for p in np.asarray(positions)]
        self.goals = [int(g) for g in np.asarray(goals)]
        self.phases = [int(p) for p in np.asarray(phases)]
        self.steps = [int(s) for s in np.asarray(steps_since_goal)]
        self.time = int(time)
        self.tiebreak = [int(x) for x in np.asarray(tiebreak)]
        self.n = len(self.pos)
        self.occupied_now = {p: i for i, p in enumerate(self.pos)}
        self.goal_of_someone = {tuple(int(x) for x in self.goal_cells[g]) for g in self.goals if g >= 0}
        self.occupied_nxt: dict = {}
        self.q_to: list = [None] * self.n
        self.act: list = [None] * self.n
        self.assigned: list = []  # agents in the order of their assignments (with repeats)

    # ------------------------------------------------------------------ rules
    def on_goal(self, i: int) -> bool:
        g = self.goals[i]
        return g >= 0 and tuple(int(x) for x in self.goal_cells[g]) == self.pos[i]

    def priority(self, i: int) -> tuple:
        steps = 0 if self.on_goal(i) else self.steps[i]
        # The JAX key packs the steps into 29 - ceil(log2 N) bits; beyond that they saturate.
        cap = 2 ** (29 - (self.n - 1).bit_length()) - 1
        return (self.phases[i], min(steps, cap), self.tiebreak[i])

    def rotation_rank(self, i: int, a: int) -> int:
        if a == _NOOP:
            return 4
        return (a - 1 - (i + self.time) % 4) % 4

    def candidates(self, i: int) -> list:
        """``[(cell, action)]`` in the order agent ``i`` tries them."""
        r, c = self.pos[i]
        out = []
        for a, (dr, dc) in enumerate(_DELTAS):
            v = (r + dr, c + dc)
            if not (0 <= v[0] < self.h and 0 <= v[1] < self.w) or self.obstacles[v]:
                continue
            if self.goals[i] >= 0:
                d = int(self.distances[self.goals[i], v[0], v[1]])
                closer = d < int(self.distances[self.goals[i], r, c])
                # "path": the closer moves in action order (LEFT < RIGHT < UP < DOWN), the
                # observation's shortest-path tie-break; everything else rotates.
                rank = a - 1 if self.tiebreak_rule == "path" and closer else self.rotation_rank(i, a)
                key = (d, rank)
            elif a == _NOOP:
                key = (-1,)  # an idle agent stays unless pushed
            else:
                key = (int(v in self.goal_of_someone), int(self.cell_goal[v] >= 0), int(v in self.occupied_now),
                       self.rotation_rank(i, a))
            out.append((key, v, a))
        out.sort(key=lambda t: t[0])
        return [(v, a) for _, v, a in out]

    # ------------------------------------------------------------------ algorithm
    def func_pibt(self, i: int) -> bool:
        for v, a in self.candidates(i):
            if v in self.occupied_nxt:  # vertex conflict
                continue
            j = self.occupied_now.get(v)
            if j is not None and self.q_to[j] == self.pos[i]:  # swap conflict
                continue
            self.q_to[i], self.act[i] = v, a
            self.occupied_nxt[v] = i
            self.assigned.append(i)
            if j is not None and j != i and self.q_to[j] is None and not self.func_pibt(j):
                continue  # priority inheritance failed: backtrack, try the next candidate
            return True
        self.q_to[i], self.act[i] = self.pos[i], _NOOP
        self.occupied_nxt[self.pos[i]] = i
        self.assigned.append(i)
        return False

    def step(self, positions, goals, phases, steps_since_goal, time, tiebreak) -> np.ndarray:
        """The joint action ``[N]`` int32 (env encoding) for one state.

        Args: ``positions [N, 2]``, ``goals [N]`` (-1 idle), ``phases [N]``,
        ``steps_since_goal [N]``, ``time`` (env step count), ``tiebreak [N]``.
        """
        self._load(positions, goals, phases, steps_since_goal, time, tiebreak)
        if sys.getrecursionlimit() < 4 * self.n + 100:
            sys.setrecursionlimit(4 * self.n + 100)
        for i in sorted(range(self.n), key=self.priority, reverse=True):
            if self.q_to[i] is None:
                self.func_pibt(i)
        return np.asarray(self.act, dtype=np.int32)

    def commit_order(self) -> np.ndarray:
        """``[N]`` int32 of the last :meth:`step`: the agents ordered by their final assignment."""
        last = {i: k for k, i in enumerate(self.assigned)}  # later assignments overwrite
        return np.asarray(sorted(range(self.n), key=last.__getitem__), dtype=np.int32)

    def plan(self, state, expert_state) -> np.ndarray:
        """:meth:`step` on an env state and a ``PIBTState`` (JAX or numpy leaves)."""
        return self.step(state.positions, state.goals, state.phases, state.steps_since_goal,
                         np.asarray(state.time), expert_state.tiebreak)

    def plan_with_order(self, state, expert_state) -> tuple[np.ndarray, np.ndarray]:
        """``(actions [N], commit_order [N])`` int32 for one state."""
        actions = self.plan(state, expert_state)
        return actions, self.commit_order()


def plan_reference(params, state, expert_state, tiebreak: str = "path") -> np.ndarray:
    """The reference joint action ``[N]`` int32 for one environment (numpy in, numpy out)."""
    return ReferencePIBT.from_params(params, tiebreak).plan(state, expert_state)


def plan_with_order_reference(params, state, expert_state, tiebreak: str = "path") -> tuple[np.ndarray, np.ndarray]:
    """``(actions [N], commit_order [N])`` int32 of the reference for one environment."""
    return ReferencePIBT.from_params(params, tiebreak).plan_with_order(state, expert_state)


def next_positions(positions: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``[N, 2]`` cells after applying ``actions [N]`` with no conflict resolution."""
    return np.asarray(positions) + np.asarray(_DELTAS)[np.asarray(actions)]
