"""The warehouse generator and the paper's presets (env/warehouse.py)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from env.analysis import connected_components, find_corridors, map_stats
from env.errors import InputError
from env.warehouse import PRESET_TARGETS, PRESETS, WarehouseSpec, generate, make_preset

PAPER_MAPS = sorted(PRESET_TARGETS)


def shelf_mask(m, spec: WarehouseSpec) -> np.ndarray:
    """Obstacles that are not the wall frame (the generator's shelves)."""
    shelves = m.obstacles.copy()
    if spec.wall:
        shelves[[0, -1], :] = False
        shelves[:, [0, -1]] = False
    return shelves


def four_neighbours(mask: np.ndarray) -> np.ndarray:
    pad = np.pad(mask, 1)
    return pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]


def test_the_paper_presets_exist():
    assert set(PAPER_MAPS) == {
        "warehouse_small", "warehouse_large", "warehouse_huge", "warehouse_huge2", "warehouse_huge3"
    }
    assert set(PAPER_MAPS) <= set(PRESETS)


@pytest.mark.parametrize("name", PAPER_MAPS)
@pytest.mark.parametrize("stat", ["rho_e", "rho_t", "v_e", "l_corr"])
def test_preset_matches_the_paper_table_within_20_percent(name, stat):
    s = map_stats(make_preset(name))
    target = PRESET_TARGETS[name][stat]
    assert abs(getattr(s, stat) / target - 1) <= 0.20, f"{name} {stat} = {getattr(s, stat):.4f}, paper {target}"


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_cells_are_well_formed(name):
    spec = PRESETS[name]
    m = make_preset(name)
    assert m.name == name
    free = m.free
    # One connected floor.
    assert connected_components(free).max() == 0
    # Pickups: free, 4-adjacent to a shelf, no duplicates, and all such cells except stations.
    pk = m.pickups
    assert len(pk) > 0 and len(np.unique(pk, axis=0)) == len(pk)
    assert free[pk[:, 0], pk[:, 1]].all()
    shelves = shelf_mask(m, spec)
    assert four_neighbours(shelves)[pk[:, 0], pk[:, 1]].all()
    # Drop-offs: the requested number of stations, free, on the map border, not pickups.
    dr = m.dropoffs
    assert len(dr) == spec.stations
    assert free[dr[:, 0], dr[:, 1]].all()
    on_border = (dr[:, 0] == 0) | (dr[:, 0] == m.height - 1) | (dr[:, 1] == 0) | (dr[:, 1] == m.width - 1)
    assert on_border.all()
    assert not {tuple(x) for x in dr} & {tuple(x) for x in pk}


def long_corridor_share(m, at_least: int = 12) -> float:
    """Share of corridor cells that lie in corridors at least ``at_least`` cells long."""
    corr = find_corridors(m.free)
    ids = corr.cell_corridor[corr.cell_corridor >= 0]
    return float((corr.lengths[ids] >= at_least).mean())


@pytest.mark.parametrize("name", PAPER_MAPS)
def test_paper_presets_have_the_warehouse_character(name):
    m = make_preset(name)
    corr = find_corridors(m.free)
    # Dense storage: at most a third of the map is floor, and much of the floor is
    # single-file corridor.
    assert m.num_free / m.obstacles.size < 0.34
    assert (corr.cell_corridor >= 0).sum() > 0.35 * m.num_free
    if name != "warehouse_huge3":
        # Long racks: most corridor cells are in corridors of 12 cells or more.
        assert long_corridor_share(m) > 0.7


def test_presets_generate_fast_and_deterministically():
    for name in PRESETS:
        t0 = time.perf_counter()
        a = make_preset(name)
        assert time.perf_counter() - t0 < 0.5, name
        b = make_preset(name)
        np.testing.assert_array_equal(a.obstacles, b.obstacles)
        np.testing.assert_array_equal(a.pickups, b.pickups)
        np.testing.assert_array_equal(a.dropoffs, b.dropoffs)


def test_huge3_layout_differs_from_huge_and_huge2():
    huge3 = map_stats(make_preset("warehouse_huge3"))
    for other in ("warehouse_huge", "warehouse_huge2"):
        s = map_stats(make_preset(other))
        assert PRESETS[other].layout == "rows"
        # Short corridors (a lattice of small islands) instead of long racks.
        assert huge3.l_corr < 0.7 * s.l_corr
        assert huge3.num_corridors > 1.5 * s.num_corridors
    assert long_corridor_share(make_preset("warehouse_huge3")) < 0.1
    assert PRESETS["warehouse_huge3"].layout == "zones"
    # huge and huge2 are one family: same footprint, both long racks.
    assert make_preset("warehouse_huge").obstacles.shape == make_preset("warehouse_huge2").obstacles.shape


def test_unknown_preset_lists_the_presets():
    with pytest.raises(InputError) as e:
        make_preset("warehouse_gigantic")
    msg = str(e.value)
    assert "warehouse_gigantic" in msg and "warehouse_small" in msg and "\n" not in msg


VARIED = WarehouseSpec(
    shelf_length=6, shelf_depth=2, block_rows=6, block_cols=4, cross_aisle_width=1,
    merge_prob=0.4, remove_prob=0.1, stations=4,
)


def test_variation_is_deterministic_per_seed_and_differs_across_seeds():
    a, b = generate(VARIED, seed=3), generate(VARIED, seed=3)
    np.testing.assert_array_equal(a.obstacles, b.obstacles)
    maps = [generate(VARIED, seed=s).obstacles for s in range(6)]
    distinct = {m.tobytes() for m in maps}
    assert len(distinct) == len(maps)
    # Without variation the seed does not matter.
    plain = dataclasses.replace(VARIED, merge_prob=0.0, remove_prob=0.0)
    np.testing.assert_array_equal(generate(plain, seed=0).obstacles, generate(plain, seed=5).obstacles)


@pytest.mark.parametrize("seed", range(8))
def test_heavy_variation_stays_connected(seed):
    spec = dataclasses.replace(VARIED, merge_prob=1.0, remove_prob=0.3, border_width=0, cross_aisle_width=2)
    m = generate(spec, seed=seed)
    assert connected_components(m.free).max() == 0
    assert len(m.dropoffs) == spec.stations


def test_merging_closes_cross_aisles_and_lengthens_corridors():
    base = WarehouseSpec(shelf_length=5, shelf_depth=2, block_rows=4, block_cols=4, cross_aisle_width=1, stations=2)
    merged = dataclasses.replace(base, merge_prob=1.0)
    a, b = generate(base), generate(merged)
    assert b.num_free < a.num_free
    assert map_stats(b).l_corr > map_stats(a).l_corr


def test_layouts_rows_and_columns_are_transposes():
    spec = WarehouseSpec(shelf_length=5, shelf_depth=2, block_rows=3, block_cols=2, stations=0)
    rows = generate(spec)
    cols = generate(dataclasses.replace(spec, layout="columns"))
    np.testing.assert_array_equal(rows.obstacles.T, cols.obstacles)


def test_generated_size_follows_the_spec():
    spec = WarehouseSpec(shelf_length=7, shelf_depth=3, block_rows=4, block_cols=3, aisle_width=1,
                         cross_aisle_width=2, border_width=2, wall=True, stations=6)
    m = generate(spec)
    assert m.height == 4 * 3 + 3 * 1 + 2 * (2 + 1)
    assert m.width == 3 * 7 + 2 * 2 + 2 * (2 + 1)
    # The aisles between block rows are single-file corridors one shelf long.
    assert np.isin(7 + 2, find_corridors(m.free).lengths)


def test_stations_without_a_wall_sit_on_the_outer_ring():
    spec = WarehouseSpec(shelf_length=4, shelf_depth=1, block_rows=3, block_cols=2, wall=False,
                         border_width=1, stations=4, station_sides=("top", "bottom"))
    m = generate(spec)
    assert sorted(m.dropoffs[:, 0].tolist()) == [0, 0, m.height - 1, m.height - 1]


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("shelf_length", 0, "shelf_length"),
        ("layout", "spiral", "layout"),
        ("station_sides", ("north",), "station side"),
        ("merge_prob", 1.5, "merge_prob"),
        ("zone_grid", (0, 2), "zone_grid"),
    ],
)
def test_bad_spec_is_an_input_error_naming_the_field(field, value, words):
    spec = dataclasses.replace(WarehouseSpec(), **{field: value})
    with pytest.raises(InputError, match=words):
        generate(spec, name="myspec")


def test_too_many_stations_is_an_input_error():
    spec = WarehouseSpec(shelf_length=3, shelf_depth=1, block_rows=2, block_cols=1, stations=40,
                         station_sides=("left",))
    with pytest.raises(InputError, match="stations do not fit"):
        generate(spec, name="cramped")


def test_load_map_resolves_presets():
    from env.map_specs import load_map

    m = load_map("warehouse_tiny")
    assert m.name == "warehouse_tiny"
    np.testing.assert_array_equal(m.obstacles, make_preset("warehouse_tiny").obstacles)
