"""``separ demo`` end to end, and one-line errors (exit 2, no traceback) for each bad input."""

from __future__ import annotations

import json

import pytest

from cli_helpers import assert_one_line_error, run_cli

SPLIT_MAPS = "split: |-\n  ..#..\n  ..#..\n"
SCENARIO = """scenarios:
  Scenario-0:
    map_name: split
    seed: 0
    agents_xy: [[0, 0], [1, 4]]
    targets_xy: [[0, 1], [0, 0]]
"""


def test_demo_runs_and_reports(capsys, tmp_path):
    (tmp_path / "room.txt").write_text(".....\n.#.#.\n.....\n")
    status, out, err = run_cli(capsys, "demo", "--map", str(tmp_path / "room.txt"), "--agents", "4", "--steps", "8",
                               "--batch", "2", "--task", "lmapf", "--json")
    assert status == 0, err
    result = json.loads(out)
    assert result["agents"] == 4 and result["height"] == 3 and result["width"] == 5
    assert result["agent_steps_per_s"] > 0 and 0 <= result["throughput"] <= 4


def test_demo_replays_a_scenario(capsys, tmp_path):
    (tmp_path / "maps.yaml").write_text(SPLIT_MAPS)
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text(SCENARIO.replace("[[0, 1], [0, 0]]", "[[0, 1], [1, 3]]"))
    status, out, err = run_cli(capsys, "demo", "--scenario", str(scen), "--scenario-map", "split", "--agents", "2",
                               "--task", "mapf", "--steps", "4", "--batch", "1", "--json")
    assert status == 0, err


def test_malformed_map_file(capsys, tmp_path):
    bad = tmp_path / "bad.map"
    bad.write_text("type octile\nheight 2\nwidth 3\nmap\n...\n.x.\n")
    status, _, err = run_cli(capsys, "demo", "--map", str(bad))
    assert_one_line_error(status, err, "bad.map", "line 6", "'x'")


def test_unknown_preset(capsys):
    status, _, err = run_cli(capsys, "demo", "--map", "warehouse_gigantic")
    assert_one_line_error(status, err, "warehouse_gigantic")


def test_malformed_scenario_file(capsys, tmp_path):
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text("scenarios: [1, 2\n")
    status, _, err = run_cli(capsys, "demo", "--scenario", str(scen), "--scenario-map", "split", "--agents", "2")
    assert_one_line_error(status, err, str(scen))


def test_scenario_without_entry(capsys, tmp_path):
    (tmp_path / "maps.yaml").write_text(SPLIT_MAPS)
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text(SCENARIO)
    status, _, err = run_cli(capsys, "demo", "--scenario", str(scen), "--scenario-map", "other", "--agents", "2")
    assert_one_line_error(status, err, "no scenario for map 'other'")


def test_unreachable_goal(capsys, tmp_path):
    (tmp_path / "maps.yaml").write_text(SPLIT_MAPS)
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text(SCENARIO)
    status, _, err = run_cli(capsys, "demo", "--scenario", str(scen), "--scenario-map", "split", "--agents", "2", "--task", "mapf")
    assert_one_line_error(status, err, "agent 1's goal (0, 0) is unreachable from its start (1, 4)")


def test_malformed_order_file(capsys, tmp_path):
    (tmp_path / "room.txt").write_text(".....\n.#.#.\n.....\n")
    orders = tmp_path / "orders.csv"
    orders.write_text("0,0,2,4\n0,1,1,1\n")
    status, _, err = run_cli(capsys, "demo", "--map", str(tmp_path / "room.txt"), "--agents", "2", "--orders", str(orders))
    assert_one_line_error(status, err, "orders.csv", "line 2", "drop-off (1, 1) is an obstacle")


def test_more_agents_than_free_cells(capsys, tmp_path):
    (tmp_path / "room.txt").write_text(".....\n.#.#.\n.....\n")
    status, _, err = run_cli(capsys, "demo", "--map", str(tmp_path / "room.txt"), "--agents", "20", "--task", "lmapf")
    assert_one_line_error(status, err, "20 agents but only 13 free start cells")


@pytest.mark.parametrize("flag", ["--agents", "--steps", "--batch"])
def test_non_positive_sizes(capsys, flag):
    status, _, err = run_cli(capsys, "demo", flag, "0")
    assert_one_line_error(status, err, flag, "got 0")


@pytest.mark.parametrize("argv, fragments", [
    (["--steps", "2000000000"], ("--steps", "1..10000000")),
    (["--batch", "99999999999"], ("--batch", "1..4096")),
    (["--agents", "32768", "--batch", "64"], ("agent slots", "--batch")),
    (["--seed", str(2**32)], ("--seed", "0..4294967295")),
    (["--max-goal-cells", "-1"], ("--max-goal-cells", "0..16777216")),
])
def test_counts_out_of_range_are_one_line(capsys, argv, fragments):
    status, _, err = run_cli(capsys, "demo", *argv)
    assert_one_line_error(status, err, *fragments)


def test_argparse_errors_are_one_line_too(capsys):
    status, _, err = run_cli(capsys, "demo", "--agents", "many")
    assert_one_line_error(status, err, "--agents")


@pytest.mark.parametrize("row, fragments", [
    # Found by tests/test_fuzz_cli.py: these were OverflowError tracebacks.
    ("99999999999999999999,0,2,4", ("line 1", "pickup (99999999999999999999, 0) is outside the 3x5 map")),
    ("0,0,2,4,99999999999999999999", ("line 1", "release step must be in 0..2147483647")),
])
def test_huge_order_fields_are_one_line(capsys, tmp_path, row, fragments):
    (tmp_path / "room.txt").write_text(".....\n.#.#.\n.....\n")
    orders = tmp_path / "orders.csv"
    orders.write_text(row + "\n")
    status, _, err = run_cli(capsys, "demo", "--map", str(tmp_path / "room.txt"), "--agents", "1", "--orders", str(orders))
    assert_one_line_error(status, err, *fragments)


@pytest.mark.parametrize("agents_xy, fragments", [
    # Found by tests/test_fuzz_cli.py: an OverflowError traceback, and silent truncation/wrapping.
    ("[[0, 99999999999999999999], [1, 4]]", ("Scenario-0", "agents_xy", "beyond 32 bits")),
    ("[[0, 1099511627776], [1, 4]]", ("Scenario-0", "agents_xy", "beyond 32 bits")),
    ("[[0, 0.5], [1, 4]]", ("Scenario-0", "agents_xy", "non-integer")),
    ("[[0, true], [1, 4]]", ("Scenario-0", "agents_xy", "non-integer")),
    ("[[0, 0], [1]]", ("Scenario-0", "agents_xy", "pairs")),
])
def test_bad_scenario_coordinates_are_one_line(capsys, tmp_path, agents_xy, fragments):
    (tmp_path / "maps.yaml").write_text(SPLIT_MAPS)
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text(SCENARIO.replace("[[0, 0], [1, 4]]", agents_xy))
    status, _, err = run_cli(capsys, "demo", "--scenario", str(scen), "--scenario-map", "split", "--agents", "2",
                             "--task", "mapf", "--steps", "2", "--batch", "1")
    assert_one_line_error(status, err, *fragments)


def test_a_scenario_file_rewritten_in_place_is_read_again(capsys, tmp_path):
    # The parse cache is keyed on the file's version, not its path alone.
    (tmp_path / "maps.yaml").write_text(SPLIT_MAPS)
    scen = tmp_path / "s-scenarios.yaml"
    scen.write_text(SCENARIO)
    argv = ["demo", "--scenario", str(scen), "--scenario-map", "split", "--agents", "2", "--task", "mapf",
            "--steps", "2", "--batch", "1"]
    run_cli(capsys, *argv)
    scen.write_text(SCENARIO.replace("seed: 0", "seed: 5"))
    status, _, err = run_cli(capsys, *argv)
    assert_one_line_error(status, err, "no scenario for map 'split' with seed 0")


def test_max_goal_cells_reaches_the_env_config():
    import dataclasses

    from env.types import EnvConfig
    from separ_jax.cli import build_parser
    from separ_jax.commands.env_args import env_config_from_args

    if "max_goal_cells" not in {f.name for f in dataclasses.fields(EnvConfig)}:
        pytest.skip("EnvConfig has no max_goal_cells")
    args = build_parser().parse_args(["demo", "--task", "lmapf", "--max-goal-cells", "40"])
    assert env_config_from_args(args).max_goal_cells == 40
    assert env_config_from_args(build_parser().parse_args(["demo"])).max_goal_cells == 0


def test_help_shows_every_count_range(capsys):
    assert run_cli(capsys, "demo", "--help")[0] == 0
    for command in ("render", "model-info"):
        assert run_cli(capsys, command, "--help")[0] == 0
    status, out, _ = run_cli(capsys, "demo", "--help")
    text = " ".join(out.split())
    for fragment in ("(1..32768; default: 64)", "(1..10000000; default: 256)", "(0..4294967295; default: 0)",
                     "(1..4096; default: 16)", "(0..16777216; default: 0)"):
        assert fragment in text, fragment
