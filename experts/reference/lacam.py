"""A readable, slow Python/numpy LaCAM: the reference of the jittable :mod:`experts.lacam`, which
the tests pin the planner to (and, through :class:`_SwapPIBT`, :mod:`experts.pibt_swap`).

Written from the algorithm (Okumura, AAAI 2023, and Kei18/py-lacam's ``LaCAM.solve``) and the
rules in the docstring of ``experts/lacam.py``, independently of the JAX code: the open list is
a Python list used as a stack, the explored set a ``dict`` keyed by configuration tuples, and
each high-level node keeps LaCAM's real low-level queue (a ``deque`` of constraint nodes whose
children are queued when the node is dequeued) where the JAX code decodes the k-th queue entry
from a counter. The successor generator is the recursive reference PIBT of
:mod:`experts.reference.pibt` with the constrained agents assigned first, as py-lacam's
``configuration_generator`` does (a constraint in vertex or swap conflict, or a PIBT root call
that fails, means "no configuration"). The g + h bound against the horizon and the restarts
after ``restart_after`` stalled expansions follow the rules in ``LaCAMConfig``'s docstring.

    ref = ReferenceLaCAM.from_params(env.params, max_nodes=1000, max_iterations=2000)
    out = ref.solve(starts, goals)   # {"status", "paths", "length", "nodes", "iterations"}
"""

from __future__ import annotations

import sys
from collections import deque

import numpy as np

from experts.reference.pibt import _DELTAS, _NOOP, ReferencePIBT

SOLVED, NO_SOLUTION, BUDGET = 1, 2, 3  # the values of experts.lacam's statuses, repeated on purpose
_DROPPING = 2


class _Low:
    """A low-level (constraint) node: agents ``who`` go to cells ``where``."""

    __slots__ = ("who", "where")

    def __init__(self, who: tuple = (), where: tuple = ()):
        self.who, self.where = who, where

    def child(self, i: int, v: tuple) -> "_Low":
        return _Low(self.who + (i,), self.where + (v,))


class _High:
    """A high-level node: a configuration, its parent, depth g (lowered by rewiring), depth at
    creation (the candidates' env time), priorities, agent order and low-level queue."""

    def __init__(self, config: tuple, parent, depth: int, elapsed: list, rank: list):
        self.config, self.parent, self.depth, self.elapsed = config, parent, depth, elapsed
        self.birth = depth
        n = len(config)
        self.order = sorted(range(n), key=lambda i: (elapsed[i], rank[i]), reverse=True)
        self.tree = deque([_Low()])


class _SwapPIBT(ReferencePIBT):
    """The reference PIBT with LaCAM2's swap operation (Kei18/lacam3 ``funcPIBT``): an agent whose
    best move needs a swap with a neighbour (a corridor they must pass each other in) tries its
    candidates in reverse order and, when its first try succeeds, pulls that neighbour into
    its own cell."""

    def _nbrs(self, v):
        out = []
        for dr, dc in _DELTAS[1:]:
            u = (v[0] + dr, v[1] + dc)
            if 0 <= u[0] < self.h and 0 <= u[1] < self.w and not self.obstacles[u]:
                out.append(u)
        return out

    def _d(self, i, v):
        return int(self.distances[self.goals[i], v[0], v[1]])

    def _goal_cell(self, a):
        """Agent a's goal cell (a subclass may give agents without a goal None)."""
        return tuple(int(x) for x in self.goal_cells[self.goals[a]])

    def _may_partner(self, i: int, j: int) -> bool:
        """Whether j may be i's swap partner at all (lacam3: always; a subclass may refuse pairs)."""
        return True

    def _excluded(self, u, vp) -> bool:
        """Not a cell to pull into: the pusher's cell, or a dead end held by an agent on its goal."""
        if u == vp:
            return True
        a = self.occupied_now.get(u)
        return len(self._nbrs(u)) == 1 and a is not None and self._goal_cell(a) == u

    def _step(self, vp, vq):
        """(free pull cells around vq, the last of them) as lacam3 counts them."""
        n, tmp = 0, None
        for u in self._nbrs(vq):
            if not self._excluded(u, vp):
                n, tmp = n + 1, u
        return n, tmp

    def swap_required(self, pusher, puller, vp, vq) -> bool:
        while self._d(pusher, vq) < self._d(pusher, vp):
            n, tmp = self._step(vp, vq)
            if n >= 2:
                return False
            if n <= 0:
                break
            vp, vq = vq, tmp
        return self._d(puller, vp) < self._d(puller, vq) and (
            self._d(pusher, vp) == 0 or self._d(pusher, vq) < self._d(pusher, vp))

    def swap_possible(self, vp0, vq0) -> bool:
        vp, vq = vp0, vq0
        while vq != vp0:
            n, tmp = self._step(vp, vq)
            if n >= 2:
                return True
            if n <= 0:
                return False
            vp, vq = vq, tmp
        return False

    def swap_agent(self, i: int, first):
        here = self.pos[i]
        if first == here:
            return None
        j = self.occupied_now.get(first)
        if j is not None and self.q_to[j] is None and self.swap_required(i, j, here, self.pos[j]) \
                and self.swap_possible(self.pos[j], here) and self._may_partner(i, j):
            return j
        for u in self._nbrs(here):
            k = self.occupied_now.get(u)
            if k is None or first == self.pos[k]:
                continue
            if self.swap_required(k, i, here, first) and self.swap_possible(first, here):
                return k if self._may_partner(i, k) else None
        return None

    def func_pibt(self, i: int) -> bool:
        cands = self.candidates(i)
        swap = self.swap_agent(i, cands[0][0])
        if swap is not None:
            cands = cands[::-1]
        for k, (v, a) in enumerate(cands):
            if v in self.occupied_nxt:
                continue
            j = self.occupied_now.get(v)
            if j is not None and self.q_to[j] == self.pos[i]:
                continue
            self.q_to[i], self.act[i] = v, a
            self.occupied_nxt[v] = i
            if j is not None and j != i and self.q_to[j] is None and not self.func_pibt(j):
                continue
            if k == 0 and swap is not None and self.q_to[swap] is None and self.pos[i] not in self.occupied_nxt:
                self.q_to[swap] = self.pos[i]
                self.act[swap] = _DELTAS.index((self.pos[i][0] - self.pos[swap][0], self.pos[i][1] - self.pos[swap][1]))
                self.occupied_nxt[self.pos[i]] = swap
            return True
        self.q_to[i], self.act[i] = self.pos[i], _NOOP
        self.occupied_nxt[self.pos[i]] = i
        return False


class ReferenceLaCAM:
    """LaCAM over one map; build once from the map constants, then :meth:`solve` per instance."""

    def __init__(self, obstacles, distances, goal_cells, cell_goal, max_nodes: int, max_iterations: int,
                 reinsert: bool = False, swap: bool = True, rewire: bool = True, horizon: int = 0,
                 bound: bool = True, restart_after: int = 10):
        self.pibt = (_SwapPIBT if swap else ReferencePIBT)(obstacles, distances, goal_cells, cell_goal, tiebreak="path")
        self.distances = np.asarray(distances)
        self.goal_cells = np.asarray(goal_cells)
        self.max_nodes, self.max_iterations, self.reinsert = max_nodes, max_iterations, reinsert
        self.rewire, self.horizon, self.bound = rewire, horizon, bound and horizon > 0
        self.restart_after = restart_after

    @classmethod
    def from_params(cls, params, **kw) -> "ReferenceLaCAM":
        return cls(np.asarray(params.obstacles), np.asarray(params.distances), np.asarray(params.goal_cells),
                   np.asarray(params.cell_goal), **kw)

    # ------------------------------------------------------------------ successor generator
    def _load(self, node: _High) -> None:
        n = len(node.config)
        self.pibt._load(np.asarray(node.config), self.goal_ids, [_DROPPING] * n, [0] * n, node.birth, [0] * n)

    def _candidates(self, node: _High, i: int) -> list:
        self._load(node)
        return [v for v, _ in self.pibt.candidates(i)]

    def _generate(self, node: _High, low: _Low):
        p = self.pibt
        self._load(node)
        for i, v in zip(low.who, low.where):
            if v in p.occupied_nxt:  # vertex conflict between constraints
                return None
            j = p.occupied_now.get(v)
            if j is not None and p.q_to[j] == p.pos[i]:  # swap between constraints
                return None
            p.q_to[i] = v
            p.occupied_nxt[v] = i
        for i in node.order:
            if p.q_to[i] is None and not p.func_pibt(i):
                return None
        q = tuple(p.q_to)
        # Never a wrong successor (the swap's pull is not checked by funcPIBT itself).
        if len(set(q)) < len(q):
            return None
        for i, v in enumerate(q):
            j = p.occupied_now.get(v)
            if j is not None and j != i and q[j] == p.pos[i]:
                return None
        return q

    # ------------------------------------------------------------------ search
    def solve(self, starts, goals) -> dict:
        """LaCAM from ``starts [N, 2]`` to goal-set ids ``goals [N]``.

        Returns ``{"status": SOLVED | NO_SOLUTION | BUDGET, "paths": [length + 1] configurations
        (tuples of (row, col)) or None, "length", "nodes", "iterations"}``.
        """
        starts = [tuple(int(x) for x in s) for s in np.asarray(starts)]
        self.goal_ids = [int(g) for g in np.asarray(goals)]
        n = len(starts)
        if sys.getrecursionlimit() < 4 * n + 100:
            sys.setrecursionlimit(4 * n + 100)
        goal = tuple(tuple(int(x) for x in self.goal_cells[g]) for g in self.goal_ids)
        d0 = [int(self.distances[g][s]) for g, s in zip(self.goal_ids, starts)]
        rank = [0] * n
        for r, i in enumerate(sorted(range(n), key=lambda i: (-d0[i], i))):
            rank[i] = n - 1 - r
        goal_ids = self.goal_ids

        def h(q):  # the makespan lower bound: the farthest agent's distance to its goal
            return max(int(self.distances[g][v]) for g, v in zip(goal_ids, q))

        def late(depth, q):  # with the bound: q at this depth cannot reach the goals within the horizon
            return self.bound and depth + h(q) > self.horizon

        root = _High(tuple(starts), None, 0, [0] * n, rank)
        open_, explored = [root], {root.config: root}
        iterations, pruned = 0, False
        stall = 0  # expansions since the last push, pop or restart

        def out(status, node=None):
            paths = None
            if node is not None:
                paths = []
                while node is not None:
                    paths.append(node.config)
                    node = node.parent
                paths.reverse()
            return {"status": status, "paths": paths, "length": len(paths) - 1 if paths else 0,
                    "nodes": len(explored), "iterations": iterations}

        while True:
            if iterations >= self.max_iterations:
                return out(BUDGET)
            iterations += 1
            node = open_[-1]
            if node.config == goal:
                return out(SOLVED, node)
            if self.bound:
                cut = node.config != goal and late(node.depth, node.config)
            else:
                cut = self.horizon > 0 and node.depth >= self.horizon
            if not node.tree or cut:
                pruned = pruned or cut
                open_.pop()
                stall = 0
                if not open_:
                    return out(BUDGET if pruned else NO_SOLUTION)
                continue
            if self.restart_after and stall >= self.restart_after:  # stuck: dive again from the start
                open_.append(root)
                stall = 0
                continue
            stall += 1
            low = node.tree.popleft()
            if len(low.who) < n:
                i = node.order[len(low.who)]
                for v in self._candidates(node, i):
                    node.tree.append(low.child(i, v))
            q = self._generate(node, low)
            if q is None:
                continue
            if q in explored:
                known = explored[q]
                if self.rewire and node.depth + 1 < known.depth:
                    known.parent, known.depth = node, node.depth + 1
                elif not self.reinsert:
                    continue
                if late(known.depth, q):
                    pruned = True
                else:
                    open_.append(known)
                    stall = 0
                continue
            if len(explored) >= self.max_nodes:
                return out(BUDGET)
            elapsed = [0 if q[i] == goal[i] else node.elapsed[i] + 1 for i in range(n)]
            new = _High(q, node, node.depth + 1, elapsed, rank)
            explored[q] = new
            if late(new.depth, q):
                pruned = True
            else:
                open_.append(new)
                stall = 0


def check_plan(obstacles, paths, starts, goal_cells) -> None:
    """Asserts ``paths [T + 1, N, 2]`` is a valid plan under SPEC §3.4: starts at ``starts``, every
    step a move to a 4-neighbour or a stay onto a free cell, no two agents in one cell, no swap,
    and every agent on its goal at the end."""
    obstacles = np.asarray(obstacles, bool)
    paths = np.asarray(paths)
    h, w = obstacles.shape
    assert np.array_equal(paths[0], np.asarray(starts)), "the plan does not start at the starts"
    assert np.array_equal(paths[-1], np.asarray(goal_cells)), "the plan does not end on the goals"
    for t in range(paths.shape[0]):
        cells = [tuple(c) for c in paths[t]]
        assert len(set(cells)) == len(cells), f"vertex conflict at step {t}"
        for r, c in cells:
            assert 0 <= r < h and 0 <= c < w and not obstacles[r, c], f"agent off the free cells at step {t}"
        if t == 0:
            continue
        prev = [tuple(c) for c in paths[t - 1]]
        for a, b in zip(prev, cells):
            assert abs(a[0] - b[0]) + abs(a[1] - b[1]) <= 1, f"a jump at step {t}"
        where = {c: i for i, c in enumerate(prev)}
        for i, (a, b) in enumerate(zip(prev, cells)):
            j = where.get(b)
            if j is not None and j != i and cells[j] == a:
                raise AssertionError(f"swap of agents {i} and {j} at step {t}")
