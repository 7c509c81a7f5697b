"""Guidance graphs: a directed, weighted version of the map that PIBT plans on (static guidance).

A guidance graph gives every move out of a free cell a positive integer cost (``weights [4, H,
W]``, directions in the env's action order LEFT, RIGHT, UP, DOWN); PIBT guided by it
(``pibt_guidance_graph`` in :mod:`experts.registry`) ranks an agent's moves by the cheapest cost
to its goal under these weights instead of by the number of steps, so traffic that costs more
against a preferred direction keeps to one-way lanes and meets less head-on. Made, stored and
loaded here::

    weights = crisscross(grid_map)                        # the default design (no file needed)
    save(path, grid_map, weights); weights = load(path, grid_map)
    table = guided_distances(grid_map.obstacles, goal_cells, weights)   # [G, H, W] int32

``python -m experts.guidance MAP --out FILE.npz [--along 1 --against 3 | --search --agents N]``
writes the design for a map, ``--search`` choosing the lane costs by rollouts of guided PIBT (a
black-box search in the manner of guidance-graph optimisation, over one parameter). A file holds
the weights, how they were made, and the map's shape and obstacle hash, so a file made for
another map is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time

import numpy as np

from env.analysis import UNREACHABLE
from env.errors import InputError
from env.types import ACTION_DELTAS

FORMAT = "separ-jax-guidance-v1"
MOVES = ACTION_DELTAS[1:]  # [4, 2] LEFT, RIGHT, UP, DOWN


def unit(obstacles: np.ndarray) -> np.ndarray:
    """``[4, H, W]`` int32 weights of the plain map: every move costs 1."""
    return np.ones((4,) + np.asarray(obstacles).shape, np.int32)


def crisscross(grid_map, along: int = 1, against: int = 3) -> np.ndarray:
    """``[4, H, W]`` int32 one-way lanes in alternating directions: row r prefers RIGHT when r is
    even and LEFT when odd, column c prefers DOWN when c is even and UP when odd; a move along
    its lane's direction costs ``along``, against it ``against`` (``1 <= along <= against``).
    The crisscross design of the guidance-graph literature (Zhang et al. 2024)."""
    if not 1 <= along <= against:
        raise InputError(f"guidance: need 1 <= along <= against, got along={along}, against={against}")
    h, w = grid_map.obstacles.shape
    rows = np.arange(h)[:, None] % 2 == 0
    cols = np.arange(w)[None, :] % 2 == 0
    weights = np.empty((4, h, w), np.int32)
    weights[0] = np.where(rows, against, along)  # LEFT: preferred on odd rows
    weights[1] = np.where(rows, along, against)  # RIGHT: preferred on even rows
    weights[2] = np.where(cols, against, along)  # UP: preferred on odd columns
    weights[3] = np.where(cols, along, against)  # DOWN: preferred on even columns
    return weights


def _edges(obstacles: np.ndarray, weights: np.ndarray):
    """``(sources, targets, costs)`` of every move between free cells (flat cell indices)."""
    h, w = obstacles.shape
    free = ~obstacles
    src, dst, cost = [], [], []
    rows, cols = np.nonzero(free)
    for d, (dr, dc) in enumerate(MOVES):
        r2, c2 = rows + dr, cols + dc
        inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        ok = inside.copy()
        ok[inside] = free[r2[inside], c2[inside]]
        src.append(rows[ok] * w + cols[ok])
        dst.append(r2[ok] * w + c2[ok])
        cost.append(weights[d, rows[ok], cols[ok]])
    return np.concatenate(src), np.concatenate(dst), np.concatenate(cost)


def guided_distances(obstacles: np.ndarray, goal_cells: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Cheapest cost from every cell to each goal cell under ``weights`` (Dijkstra backwards from
    each goal over the reversed moves, scipy's csgraph).

    Args:
      obstacles: ``[H, W]`` bool. goal_cells: ``[G, 2]`` int ``(row, col)`` free cells.
      weights: ``[4, H, W]`` positive ints, the cost of leaving a cell in each direction.
    Returns:
      ``[G, H, W]`` int32: ``out[g, r, c]`` the cost of the cheapest path from ``(r, c)`` to
      ``goal_cells[g]``; :data:`env.analysis.UNREACHABLE` on obstacles and where no path exists.
    """
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    obstacles = np.asarray(obstacles, bool)
    h, w = obstacles.shape
    src, dst, cost = _edges(obstacles, np.asarray(weights))
    reversed_moves = csr_matrix((cost.astype(np.float64), (dst, src)), shape=(h * w, h * w))
    goals = np.asarray(goal_cells, np.int64)
    dist = dijkstra(reversed_moves, directed=True, indices=goals[:, 0] * w + goals[:, 1])  # [G, H*W]
    out = np.where(np.isfinite(dist), dist, UNREACHABLE)
    return out.reshape(len(goals), h, w).astype(np.int32)


def obstacle_hash(obstacles: np.ndarray) -> str:
    """A short hash of the map's obstacles, recorded in guidance files."""
    return hashlib.sha256(np.packbits(np.asarray(obstacles, bool)).tobytes()).hexdigest()[:16]


def save(path: str, grid_map, weights: np.ndarray, record: dict | None = None) -> None:
    """Writes ``weights`` for ``grid_map`` to ``path`` (``.npz``, atomically), with ``record`` (a
    JSON-able description of how they were made) beside them."""
    from env.render import atomic_save

    check_weights(weights, grid_map.obstacles, path)
    atomic_save(path, lambda f: np.savez(
        f, format=np.array(FORMAT), weights=np.asarray(weights, np.int32), shape=np.array(grid_map.obstacles.shape),
        obstacles=np.array(obstacle_hash(grid_map.obstacles)), record=np.array(json.dumps(record or {}, sort_keys=True))))


def read_record(path: str) -> dict:
    """The ``record`` a guidance file was saved with (``{}`` if none)."""
    with np.load(path, allow_pickle=False) as data:
        return json.loads(str(data["record"])) if "record" in data.files else {}


def check_weights(weights: np.ndarray, obstacles: np.ndarray, name: str) -> np.ndarray:
    """``weights`` as ``[4, H, W]`` int32 if they fit the map (positive integers), else one
    InputError line naming ``name``."""
    weights = np.asarray(weights)
    shape = (4,) + tuple(np.asarray(obstacles).shape)
    if weights.shape != shape:
        raise InputError(f"{name}: guidance weights have shape {list(weights.shape)}, the map needs {list(shape)}")
    if not np.issubdtype(weights.dtype, np.integer) or (weights[:, ~np.asarray(obstacles, bool)] < 1).any():
        raise InputError(f"{name}: guidance weights must be integers >= 1 on every free cell")
    if weights.max() > 2**16:
        raise InputError(f"{name}: guidance weights must be at most {2**16}, got {int(weights.max())}")
    return weights.astype(np.int32)


def load(path: str, grid_map) -> np.ndarray:
    """The ``[4, H, W]`` int32 weights stored at ``path`` for ``grid_map``; one InputError line
    naming the file for a missing, malformed or other map's file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            fields = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise InputError(f"{path}: no such guidance file") from None
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a guidance file (.npz): {e}") from None
    if str(fields.get("format", "")) != FORMAT or "weights" not in fields:
        raise InputError(f"{path}: not a separ-jax guidance file (no {FORMAT} format field)")
    shape = tuple(int(x) for x in fields.get("shape", ()))
    if shape != tuple(grid_map.obstacles.shape) or str(fields.get("obstacles", "")) != obstacle_hash(grid_map.obstacles):
        raise InputError(f"{path}: made for another map (shape {list(shape)}), not {grid_map.name} "
                         f"({grid_map.obstacles.shape[0]} x {grid_map.obstacles.shape[1]})")
    return check_weights(fields["weights"], grid_map.obstacles, path)


LANE_COSTS = ((1, 2), (2, 3), (1, 3), (1, 4), (1, 5), (1, 6))
"""The (along, against) pairs :func:`search_lanes` tries."""


def search_lanes(map_spec: str, task: str, agents: int, steps: int, episodes: int, seed: int,
                 candidates=LANE_COSTS, log=lambda *_: None) -> tuple[np.ndarray, dict]:
    """The crisscross lane costs that give PIBT the most throughput on ``map_spec``: a black-box
    search (each candidate of ``candidates`` rolled out on ``episodes`` instances of ``steps``
    steps with ``agents`` agents, the keys of ``seed``; use another seed than the evaluation's).

    Returns ``(weights [4, H, W], record)``: the best design and what was measured (every
    candidate's throughput).
    """
    import jax

    from env.environment import Environment
    from env.map_specs import load_map
    from env.rollout import make_evaluation
    from env.types import EnvConfig
    from experts.policies import GuidedPIBTPolicy

    grid_map = load_map(map_spec)
    env = Environment(grid_map, EnvConfig(num_agents=agents, max_steps=steps, task=task), distances=False)
    keys = jax.random.split(jax.random.key(seed), episodes)
    goals = np.asarray(env.params.goal_cells)
    tried = []
    for along, against in candidates:
        t0 = time.perf_counter()
        table = guided_distances(grid_map.obstacles, goals, crisscross(grid_map, along, against))
        metrics, _, _ = make_evaluation(env, GuidedPIBTPolicy(agents, table))(None, env.params, None, keys)
        throughput = float(np.mean(np.asarray(metrics["goals_reached"]) / steps))
        tried.append({"along": along, "against": against, "throughput": throughput})
        log(f"guidance: along {along} against {against}: {throughput:.3f} goals/step ({time.perf_counter() - t0:.1f} s)")
    best = max(tried, key=lambda r: r["throughput"])
    record = {"design": "crisscross", "along": best["along"], "against": best["against"], "searched": tried,
              "search": {"map": map_spec, "task": task, "agents": agents, "steps": steps, "episodes": episodes,
                         "seed": seed}}
    return crisscross(grid_map, best["along"], best["against"]), record


def main(argv: list[str] | None = None) -> int:
    """``python -m experts.guidance MAP --out FILE.npz``: writes a guidance graph for MAP, the
    crisscross lanes with ``--along`` / ``--against`` costs, or with ``--search`` the lane costs
    that give PIBT the most throughput on the given instances (:func:`search_lanes`)."""
    parser = argparse.ArgumentParser(prog="python -m experts.guidance", description=main.__doc__)
    parser.add_argument("map", help="a map spec (env.map_specs.load_map)")
    parser.add_argument("--out", required=True, metavar="FILE.npz")
    parser.add_argument("--along", type=int, default=1, help="cost of a move along its lane (default: 1)")
    parser.add_argument("--against", type=int, default=3, help="cost of a move against its lane (default: 3)")
    parser.add_argument("--search", action="store_true", help="choose the lane costs by rollouts (below)")
    parser.add_argument("--task", default="lmapf", choices=("mapf", "lmapf", "mapd"), help="--search: the task")
    parser.add_argument("--agents", type=int, default=600, help="--search: agents (default: 600)")
    parser.add_argument("--steps", type=int, default=200, help="--search: steps per episode (default: 200)")
    parser.add_argument("--episodes", type=int, default=2, help="--search: instances (default: 2)")
    parser.add_argument("--seed", type=int, default=1,
                        help="--search: seed of the instances (default: 1; evaluations use 0)")
    args = parser.parse_args(argv)
    from env.map_specs import load_map

    try:
        if os.path.isdir(args.out):
            raise InputError(f"--out {args.out}: is a directory")
        for flag in ("agents", "steps", "episodes"):
            if not 1 <= getattr(args, flag) <= 2**20:
                raise InputError(f"--{flag}: must be in 1..{2**20}, got {getattr(args, flag)}")
        grid_map = load_map(args.map)
        if args.search:
            weights, record = search_lanes(args.map, args.task, args.agents, args.steps, args.episodes, args.seed,
                                           log=lambda line: print(line, file=sys.stderr))
        else:
            weights = crisscross(grid_map, args.along, args.against)
            record = {"design": "crisscross", "along": args.along, "against": args.against}
        save(args.out, grid_map, weights, record)
    except InputError as e:
        print(f"guidance: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: crisscross guidance for {grid_map.name} (along {record['along']}, "
          f"against {record['against']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
