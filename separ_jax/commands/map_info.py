"""``separ map-info MAP [--json]``: size, cell counts, corridors and PFCI of a map (SPEC §3.2)."""

from __future__ import annotations

import argparse
import json
import math

from separ_jax.commands.env_args import MAP_HELP


def register(subparsers) -> None:
    """Adds ``map-info`` and its arguments to the ``separ`` subparsers."""
    p = subparsers.add_parser(
        "map-info",
        help="print a map's size, free cells, pickups/drop-offs, corridors and PFCI",
        description=(
            "Prints a map's size, free cells, pickup and drop-off counts, corridor and endpoint "
            "counts and its Path Finding Complexity Index (rho_e, rho_t, v_e, l_corr)."
        ),
    )
    p.add_argument(
        "map",
        metavar="MAP",
        help=MAP_HELP,
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Prints :func:`env.analysis.map_stats` of ``args.map`` as text or JSON; returns 0."""
    from env.analysis import map_stats
    from env.map_specs import load_map

    grid_map = load_map(args.map)
    stats = map_stats(grid_map)
    if args.json:
        # Strict JSON: a non-finite number (v_e of a map with no edge) becomes null.
        fields = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in stats.to_dict().items()}
        print(json.dumps({"map": grid_map.name, **fields}))
        return 0
    s = stats
    lines = [
        f"map            {grid_map.name}",
        f"size           {s.height} x {s.width} ({s.height * s.width} cells)",
        f"free cells     {s.free_cells}",
        f"edges          {s.num_edges} (ordered neighbour pairs)",
        f"pickups        {s.pickups}",
        f"drop-offs      {s.dropoffs}",
        f"corridors      {s.num_corridors}",
        f"endpoints      {s.num_endpoints}",
        f"rho_e          {s.rho_e:.4f}",
        f"rho_t          {s.rho_t:.4f}",
        f"v_e            {s.v_e:.4f}",
        f"l_corr         {s.l_corr:.4f}",
    ]
    print("\n".join(lines))
    return 0
