"""Grid maps: the :class:`GridMap` type and its readers.

A map is a boolean obstacle grid ``[H, W]`` (True = obstacle) plus the MAPD cell sets (pickup
cells beside shelves and drop-off stations) and, for POGEMA maps, the cells where starts and
goals may be placed. Coordinates are ``(row, col)`` everywhere, row 0 at the top.

Readers (all raise :class:`env.errors.InputError` naming the file, and the line where there is
one):

* MovingAI ``.map`` files (``type octile``/``height``/``width``/``map`` then rows; ``.``, ``G``,
  ``S``, ``E`` free (``E``, ``S``: the League of Robot Runners' emitter and service cells); ``@``, ``O``, ``T``, ``W`` blocked) and ``.scen`` scenario files;
* POGEMA strings (``.`` free, ``#`` obstacle, and the warehouse markers ``@`` free start-only,
  ``$`` free goal-only, ``!`` free neither), single grids or a ``maps.yaml`` of them;
* numpy arrays (``bool`` or ``0/1``, True = obstacle).

:func:`env.map_specs.load_map` resolves a user-facing map spec (a preset name or one of these
files); it lives in its own module because it needs the warehouse generator, which builds on
this one.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Iterable

import numpy as np

from env.errors import InputError

MAX_SIDE = 4096
MAX_CELLS = 1 << 22

MOVINGAI_FREE = frozenset(".GSE")  # E, S: the League of Robot Runners' emitter and service cells
MOVINGAI_BLOCKED = frozenset("@OTW")
POGEMA_FREE = "."
POGEMA_OBSTACLE = "#"
POGEMA_START_ONLY = "@"
POGEMA_GOAL_ONLY = "$"
POGEMA_NEITHER = "!"
POGEMA_CHARS = frozenset(".#@$!")


@dataclasses.dataclass(frozen=True, eq=False)
class GridMap:
    """A static grid map (host-side numpy; the environment converts it once to device arrays).

    Attributes:
      obstacles: ``[H, W]`` bool, True where a cell is blocked.
      pickups: ``[P, 2]`` int32 ``(row, col)`` pickup cells (MAPD); may be empty.
      dropoffs: ``[D, 2]`` int32 ``(row, col)`` drop-off stations (MAPD); may be empty.
      start_mask: ``[H, W]`` bool, free cells where an agent may start (POGEMA ``@`` markers);
        all free cells when the source has no markers.
      goal_mask: ``[H, W]`` bool, free cells that may be goals (POGEMA ``$`` markers).
      name: a label for messages and reports.
    """

    obstacles: np.ndarray
    pickups: np.ndarray
    dropoffs: np.ndarray
    start_mask: np.ndarray
    goal_mask: np.ndarray
    name: str = "map"

    @property
    def height(self) -> int:
        return int(self.obstacles.shape[0])

    @property
    def width(self) -> int:
        return int(self.obstacles.shape[1])

    @property
    def free(self) -> np.ndarray:
        """``[H, W]`` bool, True on traversable cells."""
        return ~self.obstacles

    @property
    def num_free(self) -> int:
        return int(self.free.sum())

    def free_cells(self) -> np.ndarray:
        """``[F, 2]`` int32 ``(row, col)`` of every free cell in row-major order."""
        return np.argwhere(self.free).astype(np.int32)

    def to_string(self) -> str:
        """POGEMA-style rows (``.`` free, ``#`` obstacle)."""
        return "\n".join("".join("#" if b else "." for b in row) for row in self.obstacles)


def check_free_cells(cells, obstacles: np.ndarray, what: str) -> None:
    """Raises InputError ``"{what} (r, c) is outside the HxW map"`` / ``"... is an obstacle"``
    for the first of ``cells`` (``[K, 2]`` (row, col)) that is not a free cell of the map.

    ``what`` names the input and the cell's role, e.g. ``"orders.csv: line 3: pickup"``.
    """
    h, w = obstacles.shape
    try:
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    except (OverflowError, ValueError, TypeError):
        raise InputError(f"{what}: cells must be integer (row, col) pairs inside the {h}x{w} map") from None
    for r, c in cells:
        if not (0 <= r < h and 0 <= c < w):
            raise InputError(f"{what} ({r}, {c}) is outside the {h}x{w} map")
        if obstacles[r, c]:
            raise InputError(f"{what} ({r}, {c}) is an obstacle")


def make_map(
    obstacles: np.ndarray,
    *,
    pickups: Iterable | None = None,
    dropoffs: Iterable | None = None,
    start_mask: np.ndarray | None = None,
    goal_mask: np.ndarray | None = None,
    name: str = "map",
) -> GridMap:
    """Validates and builds a :class:`GridMap`.

    Args:
      obstacles: ``[H, W]`` array, nonzero/True = obstacle.
      pickups, dropoffs: iterables of ``(row, col)``; each must be a free cell.
      start_mask, goal_mask: optional ``[H, W]`` bool; default: every free cell.
      name: label used in error messages.
    Raises:
      InputError: bad shape, size, or a pickup/drop-off cell that is blocked or off the map.
    """
    grid = np.asarray(obstacles)
    if grid.ndim != 2:
        raise InputError(f"{name}: a map must be 2-D, got shape {grid.shape}")
    h, w = grid.shape
    if h < 1 or w < 1:
        raise InputError(f"{name}: a map must have at least one row and one column, got {h}x{w}")
    if h > MAX_SIDE or w > MAX_SIDE or h * w > MAX_CELLS:
        raise InputError(
            f"{name}: map of {h}x{w} exceeds the size limit ({MAX_SIDE} per side, {MAX_CELLS} cells)"
        )
    if grid.dtype != bool:
        if not np.issubdtype(grid.dtype, np.number) or not np.isin(grid, (0, 1)).all():
            raise InputError(f"{name}: a map array must be boolean or 0/1 (1 = obstacle)")
        grid = grid.astype(bool)
    grid = np.ascontiguousarray(grid)
    if not (~grid).any():
        raise InputError(f"{name}: the map has no free cell")

    def cells(values, what: str) -> np.ndarray:
        arr = np.asarray(list(values) if values is not None else [], dtype=np.int64).reshape(-1, 2)
        check_free_cells(arr, grid, f"{name}: {what} cell")
        return arr.astype(np.int32)

    def mask(m, what: str) -> np.ndarray:
        if m is None:
            return ~grid
        m = np.asarray(m, dtype=bool)
        if m.shape != grid.shape:
            raise InputError(f"{name}: {what} has shape {m.shape}, the map is {grid.shape}")
        return m & ~grid

    return GridMap(
        obstacles=grid,
        pickups=cells(pickups, "pickup"),
        dropoffs=cells(dropoffs, "drop-off"),
        start_mask=mask(start_mask, "start mask"),
        goal_mask=mask(goal_mask, "goal mask"),
        name=name,
    )


def from_array(array: np.ndarray, name: str = "array") -> GridMap:
    """A map from a numpy ``[H, W]`` array (bool or 0/1, True/1 = obstacle)."""
    return make_map(array, name=name)


def _rows_of(text: str) -> list[str]:
    rows = [r.rstrip("\r") for r in text.split("\n")]
    while rows and not rows[-1].strip():
        rows.pop()
    while rows and not rows[0].strip():
        rows.pop(0)
    return [r.strip() for r in rows]


def parse_pogema_string(text: str, name: str = "map", first_line: int = 1) -> GridMap:
    """Parses a POGEMA grid string.

    ``.`` free, ``#`` obstacle, ``@`` free start-only, ``$`` free goal-only, ``!`` free but
    neither start nor goal. When no marker is present, every free cell may hold starts and goals.

    Args:
      text: rows separated by newlines (surrounding blank lines and spaces are ignored).
      name: the input's name for messages (file name or ``FILE:ENTRY``).
      first_line: line number of the first row in the file, for messages.
    """
    rows = _rows_of(text)
    if not rows:
        raise InputError(f"{name}: the map is empty")
    width = len(rows[0])
    for i, row in enumerate(rows):
        line = first_line + i
        if len(row) != width:
            raise InputError(f"{name}: line {line}: row has {len(row)} cells, expected {width}")
        bad = set(row) - POGEMA_CHARS
        if bad:
            ch = sorted(bad)[0]
            raise InputError(f"{name}: line {line}: unknown map character {ch!r} (expected one of . # @ $ !)")
    chars = np.array([list(r) for r in rows])
    obstacles = chars == POGEMA_OBSTACLE
    has_markers = np.isin(chars, [POGEMA_START_ONLY, POGEMA_GOAL_ONLY, POGEMA_NEITHER]).any()
    start_mask = goal_mask = None
    if has_markers:
        start_mask = (chars == POGEMA_FREE) | (chars == POGEMA_START_ONLY)
        goal_mask = (chars == POGEMA_FREE) | (chars == POGEMA_GOAL_ONLY)
    return make_map(obstacles, start_mask=start_mask, goal_mask=goal_mask, name=name)


def _read_text(path: str) -> str:
    try:
        # utf-8-sig: a byte-order mark (as some Windows editors write) is not part of the map.
        with open(path, encoding="utf-8-sig") as f:
            return f.read()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (not UTF-8)") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def load_movingai_map(path: str) -> GridMap:
    """Reads a MovingAI ``.map`` file (``type``/``height``/``width``/``map`` header, then rows)."""
    lines = _read_text(path).split("\n")
    header: dict[str, str] = {}
    i = 0
    while i < len(lines):
        raw = lines[i].strip()
        i += 1
        if not raw:
            continue
        if raw.lower() == "map":
            break
        key, _, value = raw.partition(" ")
        if key.lower() not in ("type", "height", "width"):
            raise InputError(f"{path}: line {i}: unexpected header line {raw[:40]!r} (expected type/height/width/map)")
        header[key.lower()] = value.strip()
    else:
        raise InputError(f"{path}: no 'map' line: not a MovingAI .map file")
    for key in ("height", "width"):
        if key not in header:
            raise InputError(f"{path}: header has no '{key}' line")
        if not header[key].isdigit() or int(header[key]) < 1:
            raise InputError(f"{path}: header '{key}' must be a positive integer, got {header[key]!r}")
    h, w = int(header["height"]), int(header["width"])
    if h > MAX_SIDE or w > MAX_SIDE or h * w > MAX_CELLS:
        raise InputError(f"{path}: map of {h}x{w} exceeds the size limit ({MAX_SIDE} per side, {MAX_CELLS} cells)")
    first_row_line = i + 1
    rows = [r.rstrip("\r") for r in lines[i:]]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) != h:
        raise InputError(f"{path}: header says height {h} but the file has {len(rows)} map rows")
    grid = np.zeros((h, w), dtype=bool)
    for r, row in enumerate(rows):
        line = first_row_line + r
        if len(row) != w:
            raise InputError(f"{path}: line {line}: row has {len(row)} cells, header says width {w}")
        for c, ch in enumerate(row):
            if ch in MOVINGAI_BLOCKED:
                grid[r, c] = True
            elif ch not in MOVINGAI_FREE:
                raise InputError(f"{path}: line {line}: unknown map character {ch!r} at column {c}")
    return make_map(grid, name=os.path.basename(path))


@dataclasses.dataclass(frozen=True)
class ScenarioTask:
    """One start/goal pair of a MovingAI ``.scen`` file, in ``(row, col)``."""

    start: tuple[int, int]
    goal: tuple[int, int]
    map_name: str
    optimal_length: float


def load_movingai_scen(path: str, grid: GridMap | None = None) -> list[ScenarioTask]:
    """Reads a MovingAI ``.scen`` file (``version 1``, then tab-separated tasks; x is the column).

    When ``grid`` is given, every start and goal must be a free cell of it.
    """
    text = _read_text(path)
    tasks: list[ScenarioTask] = []
    for lineno, raw in enumerate(text.split("\n"), start=1):
        line = raw.strip()
        if not line:
            continue
        if lineno == 1 and line.lower().startswith("version"):
            continue
        parts = line.split()
        if len(parts) != 9:
            raise InputError(f"{path}: line {lineno}: expected 9 fields (bucket map width height sx sy gx gy length), got {len(parts)}")
        try:
            _, map_name = int(parts[0]), parts[1]
            w, h, sx, sy, gx, gy = (int(p) for p in parts[2:8])
            length = float(parts[8])
        except ValueError:
            raise InputError(f"{path}: line {lineno}: non-numeric field") from None
        if grid is not None:
            if (h, w) != (grid.height, grid.width):
                raise InputError(f"{path}: line {lineno}: scenario is for a {h}x{w} map, the map is {grid.height}x{grid.width}")
            check_free_cells([(sy, sx)], grid.obstacles, f"{path}: line {lineno}: start")
            check_free_cells([(gy, gx)], grid.obstacles, f"{path}: line {lineno}: goal")
        tasks.append(ScenarioTask(start=(sy, sx), goal=(gy, gx), map_name=map_name, optimal_length=length))
    if not tasks:
        raise InputError(f"{path}: no tasks in the scenario file")
    return tasks


def load_yaml(path: str):
    """Reads a YAML file with the C loader when available (POGEMA's files are megabytes)."""
    import yaml

    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    text = _read_text(path)
    try:
        return yaml.load(text, Loader=loader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(e, "problem", None) or "malformed YAML"
        raise InputError(f"{path}: {where}{problem}") from None


def _pogema_yaml_entries(path: str) -> tuple[dict, dict[str, int]]:
    """The raw ``{name: value}`` mapping of a ``maps.yaml`` and each block's first grid line."""
    data = load_yaml(path)
    if not isinstance(data, dict) or not data:
        raise InputError(f"{path}: expected a mapping of map names to grid strings")
    return data, _block_first_lines(_read_text(path))


def _parse_entry(path: str, name, text, first_rows: dict[str, int]) -> GridMap:
    """One ``maps.yaml`` entry as a GridMap; errors name ``FILE:ENTRY`` (and the file line)."""
    if not isinstance(text, str):
        raise InputError(f"{path}: entry {name!r} is not a grid string")
    return parse_pogema_string(text, name=f"{path}:{name}", first_line=first_rows.get(str(name), 1))


def load_pogema_maps_yaml(path: str) -> dict[str, GridMap]:
    """Reads a POGEMA ``maps.yaml`` (name -> grid string) into ``{name: GridMap}``.

    Every entry is parsed, so one bad entry fails the whole file (naming it); to read one map,
    use :func:`load_pogema_map`, which checks only that entry.
    """
    data, first_rows = _pogema_yaml_entries(path)
    return {str(name): _parse_entry(path, name, text, first_rows) for name, text in data.items()}


def _block_first_lines(text: str) -> dict[str, int]:
    """File line of the first grid row of each ``name: |`` block entry (for error messages)."""
    import re

    out = {}
    lines = text.split("\n")
    for i, line in enumerate(lines):
        m = re.match(r"""^["']?([^"':]+)["']?\s*:\s*[|>]""", line)
        if m:
            j = i + 1
            while j < len(lines) and not lines[j].strip():
                j += 1
            out[m.group(1).strip()] = j + 1
    return out


def load_pogema_map(path: str, entry: str) -> GridMap:
    """One entry of a POGEMA ``maps.yaml``.

    Only that entry is validated: a problem in another entry of the file (a ragged row, no free
    cell) does not stop this one from loading. The YAML itself must still parse.

    Raises:
      InputError: the file is not a maps.yaml, has no such entry, or the entry is malformed
        (the message names ``FILE:ENTRY`` and the line).
    """
    data, first_rows = _pogema_yaml_entries(path)
    names = {str(name): name for name in data}  # YAML keys may be numbers; specs are strings
    if entry not in names:
        near = ", ".join(sorted(names)[:5])
        raise InputError(f"{path}: no map named {entry!r} (has {len(names)} maps, e.g. {near})")
    key = names[entry]
    return _parse_entry(path, key, data[key], first_rows)
