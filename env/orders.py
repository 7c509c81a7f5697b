"""MAPD order files: CSV rows ``pickup_row,pickup_col,drop_row,drop_col[,release_step]``.

A first line that is not numeric is taken as a header. Blank lines and lines starting with
``#`` are skipped. Every bad row is rejected with its line number. Orders are released at
their step (default 0, at most 2^31 - 1) and handed out in file order; rows whose release steps are out of order
are stably sorted by release.
"""

from __future__ import annotations

import csv
import io

import numpy as np

from env.environment import OrderTable
from env.errors import InputError
from env.maps import GridMap, _read_text, check_free_cells

MAX_RELEASE = int(np.iinfo(np.int32).max)  # release steps are int32 on device


def parse_orders_csv(text: str, grid_map: GridMap, name: str = "orders") -> OrderTable:
    """Parses order CSV text against ``grid_map`` (cells must be free and on the map)."""
    rows = []
    for lineno, fields in enumerate(csv.reader(io.StringIO(text)), start=1):
        fields = [f.strip() for f in fields]
        if not fields or not any(fields) or fields[0].startswith("#"):
            continue
        if not rows and lineno == 1 and not fields[0].lstrip("-").isdigit():
            continue  # header
        if len(fields) not in (4, 5):
            raise InputError(f"{name}: line {lineno}: expected 4 or 5 fields (pickup_row,pickup_col,drop_row,drop_col[,release_step]), got {len(fields)}")
        try:
            values = [int(f) for f in fields]
        except ValueError:
            raise InputError(f"{name}: line {lineno}: fields must be integers") from None
        pr, pc, dr, dc = values[:4]
        release = values[4] if len(values) == 5 else 0
        h, w = grid_map.obstacles.shape
        for role, (r, c) in (("pickup", (pr, pc)), ("drop-off", (dr, dc))):
            # Bounds in Python ints first: a huge field must not overflow a fixed-width array.
            if not (0 <= r < h and 0 <= c < w):
                raise InputError(f"{name}: line {lineno}: {role} ({r}, {c}) is outside the {h}x{w} map")
            check_free_cells([(r, c)], grid_map.obstacles, f"{name}: line {lineno}: {role}")
        if not 0 <= release <= MAX_RELEASE:
            raise InputError(f"{name}: line {lineno}: release step must be in 0..{MAX_RELEASE}, got {release}")
        rows.append((pr, pc, dr, dc, release))
    if not rows:
        raise InputError(f"{name}: no orders in the file")
    arr = np.asarray(rows, dtype=np.int32)
    arr = arr[np.argsort(arr[:, 4], kind="stable")]
    return OrderTable(pickups=arr[:, 0:2].copy(), dropoffs=arr[:, 2:4].copy(), release=arr[:, 4].copy(), name=name)


def load_orders_csv(path: str, grid_map: GridMap) -> OrderTable:
    """Reads an order CSV file (see :func:`parse_orders_csv`)."""
    return parse_orders_csv(_read_text(path), grid_map, name=path)
