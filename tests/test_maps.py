"""Map readers (env/maps.py): round trips, the shared benchmark maps, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cli_helpers import assert_one_line_input_error
from env.errors import InputError
from env.map_specs import load_map
from env.maps import (
    from_array,
    load_movingai_map,
    load_movingai_scen,
    load_pogema_map,
    load_pogema_maps_yaml,
    make_map,
    parse_pogema_string,
)


@st.composite
def obstacle_grids(draw):
    """``[H, W]`` bool obstacle grids with at least one free cell."""
    h = draw(st.integers(1, 12))
    w = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    p = draw(st.sampled_from([0.0, 0.3, 0.6, 0.9]))
    grid = np.random.default_rng(seed).random((h, w)) < p
    grid[draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))] = False
    return grid


def write_movingai(path, grid: np.ndarray, blocked: str = "@", free: str = ".") -> None:
    """A MovingAI .map writer (only the tests need one)."""
    h, w = grid.shape
    rows = ["".join(blocked if b else free for b in row) for row in grid]
    path.write_text(f"type octile\nheight {h}\nwidth {w}\nmap\n" + "\n".join(rows) + "\n")


# ----------------------------------------------------------------------------- round trips


@settings(max_examples=80, deadline=None)
@given(grid=obstacle_grids())
def test_pogema_string_round_trip(grid):
    m = from_array(grid)
    back = parse_pogema_string(m.to_string())
    np.testing.assert_array_equal(back.obstacles, grid)
    assert back.start_mask.tolist() == (~grid).tolist()  # no markers: every free cell
    assert back.goal_mask.tolist() == (~grid).tolist()


@settings(max_examples=40, deadline=None)
@given(grid=obstacle_grids(), blocked=st.sampled_from("@OTW"), free=st.sampled_from(".GSE"))
def test_movingai_round_trip(tmp_path_factory, grid, blocked, free):
    path = tmp_path_factory.mktemp("mai") / "g.map"
    write_movingai(path, grid, blocked, free)
    m = load_movingai_map(str(path))
    np.testing.assert_array_equal(m.obstacles, grid)
    assert m.name == "g.map"
    np.testing.assert_array_equal(load_map(str(path)).obstacles, grid)


def test_numpy_array_maps(tmp_path):
    grid = np.array([[0, 1, 0], [0, 0, 0]])
    np.testing.assert_array_equal(from_array(grid).obstacles, grid.astype(bool))
    np.save(tmp_path / "g.npy", grid)
    np.testing.assert_array_equal(load_map(str(tmp_path / "g.npy")).obstacles, grid.astype(bool))
    with pytest.raises(InputError, match="boolean or 0/1"):
        from_array(np.array([[0, 2]]), name="twos")


def test_pogema_markers():
    m = parse_pogema_string("@$\n!#\n..")
    np.testing.assert_array_equal(m.obstacles, [[0, 0], [0, 1], [0, 0]])
    np.testing.assert_array_equal(m.start_mask, [[1, 0], [0, 0], [1, 1]])
    np.testing.assert_array_equal(m.goal_mask, [[0, 1], [0, 0], [1, 1]])


# ----------------------------------------------------------------------------- shared maps


def test_shared_mazes_maps_yaml(shared_maps):
    path = shared_maps / "mazes" / "maps.yaml"
    maps = load_pogema_maps_yaml(str(path))
    assert len(maps) == 128
    m = maps["validation-mazes-seed-000"]
    assert (m.height, m.width) == (21, 21)
    # Each entry equals its plain grid file.
    for name in ("validation-mazes-seed-000", "validation-mazes-seed-011", "validation-mazes-seed-127"):
        grid_file = shared_maps / "mazes" / "grids" / f"{name}.txt"
        np.testing.assert_array_equal(load_map(str(grid_file)).obstacles, maps[name].obstacles)
        np.testing.assert_array_equal(load_map(f"{path}:{name}").obstacles, maps[name].obstacles)


def test_shared_random_maps_yaml(shared_maps):
    maps = load_pogema_maps_yaml(str(shared_maps / "random" / "maps.yaml"))
    assert len(maps) == 128
    assert all(m.num_free > 0 for m in maps.values())


def test_shared_warehouse_map_with_markers(shared_maps):
    path = shared_maps / "warehouse" / "maps.yaml"
    m = load_pogema_map(str(path), "wfi_warehouse")
    assert (m.height, m.width) == (33, 46)
    # Row 1: ".$$.$$.@@@@@@@@@@.@@@@@@@@@@.@@@@@@@@@@.$$.$$."; row 2 holds the shelves.
    assert m.obstacles[2, 7:17].all() and not m.obstacles[1].any()
    assert m.start_mask[1, 7] and not m.goal_mask[1, 7]  # '@': start only
    assert m.goal_mask[1, 1] and not m.start_mask[1, 1]  # '$': goal only
    assert m.start_mask[0, 0] and m.goal_mask[0, 0]  # '.': both
    assert not (m.start_mask & m.obstacles).any() and not (m.goal_mask & m.obstacles).any()
    variant = load_pogema_map(str(shared_maps / "warehouse" / "maps_variantB_MAPF-GPT.yaml"), "wfi_warehouse")
    np.testing.assert_array_equal(variant.obstacles, m.obstacles)  # same walls, other markers


@pytest.mark.parametrize(
    "name, size",
    [
        ("empty-32-32", (32, 32)),
        ("maze-32-32-2", (32, 32)),
        ("den520d", (257, 256)),
        ("warehouse-10-20-10-2-1", (63, 161)),
        ("warehouse-20-40-10-2-2", (164, 340)),
    ],
)
def test_shared_movingai_maps(shared_maps, name, size):
    m = load_map(str(shared_maps / "movingai" / f"{name}.map"))
    assert (m.height, m.width) == size
    if name == "empty-32-32":
        assert not m.obstacles.any()
    else:
        assert m.obstacles.any() and m.num_free > 0


def test_shared_movingai_scen(shared_maps):
    d = shared_maps / "movingai"
    grid = load_movingai_map(str(d / "random-32-32-10.map"))
    tasks = load_movingai_scen(str(d / "random-32-32-10-random-1.scen"), grid)
    assert len(tasks) == 461
    # First line: "3 random-32-32-10.map 32 32 11 6 7 18 13.65685425" (x is the column).
    assert tasks[0].start == (6, 11) and tasks[0].goal == (18, 7)
    assert tasks[0].map_name == "random-32-32-10.map"
    assert tasks[0].optimal_length == pytest.approx(13.65685425)
    big = load_movingai_scen(
        str(d / "warehouse-20-40-10-2-2-10000agents-1.scen"),
        load_movingai_map(str(d / "warehouse-20-40-10-2-2.map")),
    )
    assert len(big) == 10000
    assert big[0].start == (121, 176)


# ----------------------------------------------------------------------------- bad input


def test_pogema_wrong_row_length(tmp_path):
    p = tmp_path / "ragged.txt"
    p.write_text("...\n..\n...\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "ragged.txt", "line 2")


def test_pogema_unknown_character(tmp_path):
    p = tmp_path / "odd.txt"
    p.write_text("...\n.x.\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "odd.txt", "line 2", "'x'")


def test_yaml_entry_with_bad_row_names_file_and_entry(tmp_path):
    p = tmp_path / "maps.yaml"
    p.write_text('"good": |-\n  ..\n  ..\n"bad": |-\n  ..\n  .\n')
    assert load_map(f"{p}:good").obstacles.shape == (2, 2)  # only the entry asked for is validated
    with pytest.raises(InputError) as e:
        load_map(f"{p}:bad")
    assert_one_line_input_error(e, "maps.yaml:bad", "line 6")
    with pytest.raises(InputError) as e:
        load_pogema_maps_yaml(str(p))  # reading every map still validates every entry
    assert_one_line_input_error(e, "maps.yaml:bad", "line 6")


def test_yaml_bad_entry_does_not_break_the_others(tmp_path, capsys):
    """An entry with no free cell (or no grid at all) fails only when it is the one asked for."""
    from cli_helpers import assert_one_line_error, run_cli

    p = tmp_path / "maps.yaml"
    p.write_text('"dis": |-\n  .#.\n  ...\n"solid": |-\n  ##\n  ##\n"number": 7\n')
    m = load_map(f"{p}:dis")
    assert m.name.endswith("maps.yaml:dis") and m.num_free == 5
    status, out, err = run_cli(capsys, "map-info", f"{p}:dis", "--json")
    assert status == 0 and err == "" and '"free_cells": 5' in out
    with pytest.raises(InputError) as e:
        load_map(f"{p}:solid")
    msg = assert_one_line_input_error(e, "maps.yaml:solid", "no free cell")
    assert "dis" not in msg.replace(str(tmp_path), "")
    status, _, err = run_cli(capsys, "map-info", f"{p}:solid")
    assert_one_line_error(status, err, "maps.yaml:solid", "no free cell")
    with pytest.raises(InputError) as e:
        load_map(f"{p}:number")
    assert_one_line_input_error(e, "maps.yaml", "'number'", "not a grid string")


def test_movingai_wrong_row_length(tmp_path):
    p = tmp_path / "short.map"
    p.write_text("type octile\nheight 2\nwidth 3\nmap\n...\n..\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "short.map", "line 6", "width 3")


def test_movingai_unknown_character(tmp_path):
    p = tmp_path / "char.map"
    p.write_text("type octile\nheight 1\nwidth 3\nmap\n.?.\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "char.map", "line 5", "'?'")


def test_movingai_bad_header(tmp_path):
    p = tmp_path / "hdr.map"
    p.write_text("type octile\nheight 1\nbreadth 3\nmap\n...\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "hdr.map", "line 3", "breadth")


def test_movingai_missing_height(tmp_path):
    p = tmp_path / "noh.map"
    p.write_text("type octile\nwidth 3\nmap\n...\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "noh.map", "height")


def test_movingai_height_disagrees_with_rows(tmp_path):
    p = tmp_path / "rows.map"
    p.write_text("type octile\nheight 3\nwidth 3\nmap\n...\n...\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "rows.map", "height 3", "2 map rows")


def test_scen_non_numeric_field(tmp_path):
    p = tmp_path / "bad.scen"
    p.write_text("version 1\n0\tg.map\t3\t1\t0\t0\t2\t0\t2\n0\tg.map\t3\t1\tzero\t0\t2\t0\t2\n")
    with pytest.raises(InputError) as e:
        load_movingai_scen(str(p))
    assert_one_line_input_error(e, "bad.scen", "line 3", "non-numeric")


def test_scen_wrong_field_count(tmp_path):
    p = tmp_path / "few.scen"
    p.write_text("version 1\n0\tg.map\t3\t1\t0\t0\n")
    with pytest.raises(InputError) as e:
        load_movingai_scen(str(p))
    assert_one_line_input_error(e, "few.scen", "line 2", "9 fields")


def test_scen_start_on_obstacle(tmp_path):
    grid = make_map(np.array([[False, True, False]]), name="g.map")
    p = tmp_path / "wall.scen"
    # x = 1 is the column: (0, 1) is the obstacle.
    p.write_text("version 1\n0\tg.map\t3\t1\t0\t0\t2\t0\t2\n0\tg.map\t3\t1\t1\t0\t2\t0\t1\n")
    with pytest.raises(InputError) as e:
        load_movingai_scen(str(p), grid)
    assert_one_line_input_error(e, "wall.scen", "line 3", "start (0, 1)", "obstacle")
    assert len(load_movingai_scen(str(p))) == 2  # without a grid the cells are not checked


def test_scen_for_another_map_size(tmp_path):
    grid = make_map(np.zeros((2, 2), bool))
    p = tmp_path / "size.scen"
    p.write_text("version 1\n0\tg.map\t3\t1\t0\t0\t2\t0\t2\n")
    with pytest.raises(InputError) as e:
        load_movingai_scen(str(p), grid)
    assert_one_line_input_error(e, "size.scen", "line 2", "1x3")


def test_missing_file(tmp_path):
    for spec in (tmp_path / "gone.map", tmp_path / "gone.txt"):
        with pytest.raises(InputError) as e:
            load_map(str(spec))
        assert_one_line_input_error(e, str(spec), "no such file")
    with pytest.raises(InputError) as e:
        load_movingai_scen(str(tmp_path / "gone.scen"))
    assert_one_line_input_error(e, "gone.scen", "no such file")


def test_directory_instead_of_file(tmp_path):
    d = tmp_path / "folder.map"
    d.mkdir()
    with pytest.raises(InputError) as e:
        load_map(str(d))
    assert_one_line_input_error(e, "folder.map", "directory")


def test_unknown_preset_or_path():
    with pytest.raises(InputError) as e:
        load_map("warehouse_gigantic")
    assert_one_line_input_error(e, "warehouse_gigantic", "warehouse_small")


def test_yaml_without_the_entry(tmp_path):
    p = tmp_path / "maps.yaml"
    p.write_text('"a": |-\n  ..\n')
    with pytest.raises(InputError) as e:
        load_map(f"{p}:b")
    assert_one_line_input_error(e, "maps.yaml", "'b'")
    with pytest.raises(InputError) as e:
        load_map(str(p))  # a maps.yaml without :NAME
    assert_one_line_input_error(e, "maps.yaml", ":NAME")


def test_malformed_yaml(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text('"a": [unclosed\n')
    with pytest.raises(InputError) as e:
        load_map(f"{p}:a")
    assert_one_line_input_error(e, "broken.yaml", "line")


def test_map_with_no_free_cell(tmp_path):
    p = tmp_path / "solid.txt"
    p.write_text("##\n##\n")
    with pytest.raises(InputError) as e:
        load_map(str(p))
    assert_one_line_input_error(e, "solid.txt", "no free cell")


def test_pickup_on_an_obstacle_is_rejected():
    with pytest.raises(InputError) as e:
        make_map(np.array([[False, True]]), pickups=[(0, 1)], name="shelfmap")
    assert_one_line_input_error(e, "shelfmap", "pickup cell (0, 1)", "obstacle")
