"""Fuzzing the ``separ`` CLI's input parsers with hypothesis (SPEC §8: bad input is one line).

Every test feeds generated files or arguments to :func:`separ_jax.cli.main` in this process and
asserts the contract: exit status 0 (the input was fine), or exit status 2 with exactly one
``separ: error: ...`` line on stderr; never a traceback, never an exception escaping ``main``.

Inputs covered: POGEMA grid ``.txt`` and MovingAI ``.map`` map text (``separ map-info``), ``.npy``
arrays of odd dtypes and shapes (``separ map-info``), POGEMA scenario YAML (``separ demo
--scenario``), MAPD order CSV (``separ demo --orders``), TOML configs (``separ train --config
--print-config``), checkpoint files with fuzzed metadata (``separ eval --checkpoint``) and every
count argument of every command. Inputs that would start real work keep it tiny (one agent,
two steps, one environment) or stop before it (``--print-config``, an empty checkpoint).

Each strategy runs twice: a small, derandomized budget in the default suite (the whole file in
well under a minute on a 2-core CPU) and a large one under ``-m slow``.
"""

from __future__ import annotations

import itertools
import json
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from separ_jax.cli import main

QUICK, THOROUGH = 4, 40  # budget multipliers: default suite, -m slow
BUDGETS = [pytest.param(QUICK, id="quick"), pytest.param(THOROUGH, id="thorough", marks=pytest.mark.slow)]
_names = itertools.count()


def fuzz(examples: int):
    """Hypothesis settings for ``examples`` examples: derandomized (CI is deterministic), no
    deadline (a first jit compile takes seconds), no example database."""
    return settings(max_examples=examples, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large, HealthCheck.filter_too_much])


def assert_contract(capsys, argv: list[str]) -> int:
    """Runs ``separ ARGV`` in process: exit 0, or exit 2 with one ``separ: error:`` line."""
    capsys.readouterr()  # drop anything an earlier example left behind
    try:
        status = main(argv)
    except BaseException as e:  # noqa: BLE001 - anything escaping main breaks the contract
        pytest.fail(f"separ {' '.join(argv)}: {type(e).__name__} escaped main: {e}")
    out, err = capsys.readouterr()
    assert "Traceback" not in err and "Traceback" not in out, err
    if status == 0:
        return status
    lines = err.strip().splitlines()
    assert status == 2, (argv, status, err)
    assert len(lines) == 1 and lines[0].startswith("separ: error: "), (argv, err)
    return status


def write(folder, suffix: str, data) -> str:
    """``data`` (str or bytes) in a fresh file of ``folder`` (fresh: readers may cache by path)."""
    path = os.path.join(str(folder), f"f{next(_names)}{suffix}")
    with open(path, "wb") as f:
        f.write(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    return path


# ------------------------------------------------------------------------------ strategies
# Text that is mostly made of the formats' own characters, so the parsers get past their first
# check, plus arbitrary unicode and raw bytes (non-UTF-8, NUL, BOM).
MAP_CHARS = ".#@$!GSTOW \t\r\n"
map_rows = st.lists(st.text(alphabet=".#@$!", min_size=0, max_size=8), min_size=0, max_size=8)
grid_text = st.one_of(
    map_rows.map("\n".join),
    st.text(alphabet=MAP_CHARS, max_size=80),
    st.text(max_size=40),
)
raw_bytes = st.one_of(st.binary(max_size=64), st.just(b"\xef\xbb\xbf..\n.#\n"), st.just(b"..\n\xff\xfe\n"))
numberish = st.one_of(st.integers(-3, 12), st.integers(-2**70, 2**70), st.sampled_from(["", "x", "1.5", "0x10", "1e3",
                                                                                       "nan", "-0", "٣"]))


@st.composite
def movingai_text(draw):
    h, w = draw(numberish), draw(numberish)
    rows = draw(st.lists(st.text(alphabet=".@GSTOW#x", max_size=8), max_size=8))
    header = draw(st.sampled_from(["type octile\nheight {h}\nwidth {w}\nmap\n", "type octile\nwidth {w}\nheight {h}\nmap\n",
                                   "height {h}\nwidth {w}\nmap\n", "type octile\nheight {h}\nmap\n", "{h} {w}\n",
                                   "type octile\nheight {h}\nwidth {w}\nmap\n\n"]))
    return header.format(h=h, w=w) + "\n".join(rows) + draw(st.sampled_from(["", "\n", "\r\n"]))


ODD_DTYPES = st.sampled_from([np.bool_, np.int8, np.uint8, np.int16, np.int32, np.int64, np.uint64, np.float16,
                              np.float32, np.float64, np.complex64, "U2", "S1", "M8[D]", "m8[s]"])
npy_arrays = st.one_of(
    hnp.arrays(dtype=ODD_DTYPES, shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6)),
    hnp.arrays(dtype=st.sampled_from([np.bool_, np.uint8, np.int64, np.float64]),
               shape=st.tuples(st.integers(0, 24), st.integers(0, 24)),
               elements=st.sampled_from([0, 1])),
    hnp.arrays(dtype=np.float64, shape=st.tuples(st.integers(1, 6), st.integers(1, 6)),
               elements=st.sampled_from([0.0, 1.0, 0.5, -1.0, np.nan, np.inf, 2.0])),
    hnp.arrays(dtype=np.dtype([("a", np.int8), ("b", np.float32)]), shape=st.tuples(st.integers(1, 4), st.integers(1, 4))),
)

coord = st.one_of(st.integers(-2, 6), st.integers(-2**40, 2**40), st.floats(allow_nan=True), st.text(max_size=2),
                  st.none())
point = st.one_of(st.lists(coord, min_size=2, max_size=2), st.lists(st.integers(0, 4), min_size=0, max_size=3), coord)
goal_seq = st.one_of(point, st.lists(st.lists(st.integers(-1, 5), min_size=2, max_size=2), min_size=0, max_size=3))
yaml_scalar = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(), st.text(max_size=6))


ROOM = ".....\n.#.#.\n.....\n"  # the 3 x 5 map of the scenario and order tests
ROOM_FREE = [[r, c] for r, row in enumerate(ROOM.split()) for c, ch in enumerate(row) if ch == "."]
small_pair = st.one_of(st.sampled_from(ROOM_FREE), st.lists(st.integers(-1, 5), min_size=2, max_size=2))


@st.composite
def scenario_entry(draw):
    """Mostly plausible entries (map ``room``, seed 0, small coordinates: some valid, some on
    obstacles or off the map) with some fields replaced by junk or missing."""
    n = draw(st.integers(1, 3))
    lifelong = draw(st.booleans())
    goal = st.lists(small_pair, min_size=1, max_size=3) if lifelong else small_pair
    entry = {
        "map_name": "room",
        "seed": 0,
        "agents_xy": draw(st.lists(small_pair, min_size=n, max_size=n)),
        "targets_xy": draw(st.lists(goal, min_size=n, max_size=n)),
    }
    if draw(st.integers(0, 2)) == 0:  # junk in one or two fields
        junk = {"map_name": st.one_of(yaml_scalar, st.just("other")),
                "seed": st.one_of(yaml_scalar, st.integers(-2**40, 2**40)),
                "agents_xy": st.one_of(st.lists(point, min_size=n, max_size=n), yaml_scalar),
                "targets_xy": st.one_of(st.lists(goal_seq, min_size=0, max_size=n + 1), yaml_scalar)}
        for key in draw(st.lists(st.sampled_from(sorted(junk)), min_size=1, max_size=2, unique=True)):
            entry[key] = draw(junk[key])
    for key in draw(st.lists(st.sampled_from(sorted(entry)), max_size=1, unique=True)) if draw(st.integers(0, 5)) == 0 else []:
        del entry[key]
    return entry


@st.composite
def scenario_yaml(draw):
    import yaml

    kind = draw(st.integers(0, 9))
    if kind == 0:
        return draw(st.one_of(st.text(alphabet="scenario:[]{}-,0123 \n'\"&*!|>", max_size=60), raw_bytes))
    entries = draw(st.dictionaries(st.one_of(st.text(max_size=5), st.integers(-2, 2)), scenario_entry(),
                                   min_size=1 if kind > 2 else 0, max_size=2))
    data = {"scenarios": entries} if kind > 1 else draw(yaml_scalar)
    return yaml.safe_dump(data, allow_unicode=True)


ROOM_YAML = "room: |-\n" + "".join(f"  {row}\n" for row in ROOM.split())
maps_yaml = st.one_of(
    st.just(ROOM_YAML), st.just(ROOM_YAML), st.just(ROOM_YAML), st.just(ROOM_YAML),
    map_rows.map(lambda rows: "room: |-\n" + "".join(f"  {r}\n" for r in rows) if rows else "room: ''\n"),
    st.text(alphabet="room:|-.#\n '", max_size=40),
)

csv_field = st.one_of(st.integers(-2, 5), st.integers(-2**64, 2**64), st.sampled_from(["", " ", "a", "1.0", "+1", "--1",
                                                                                       "#", "1_0", "²", "\x00"]))
order_row = st.lists(csv_field, min_size=0, max_size=7).map(lambda fs: ",".join(str(f) for f in fs))
# Mostly rows of 4 or 5 small integers (free cells, obstacles, off-map cells, release steps),
# so that some files are valid and reach the environment.
plausible_row = st.lists(st.one_of(st.integers(-1, 5), st.integers(-1, 5), st.integers(-1, 5), csv_field),
                         min_size=4, max_size=5).map(lambda fs: ",".join(str(f) for f in fs))
orders_csv = st.one_of(
    st.lists(plausible_row, min_size=1, max_size=5).map("\n".join),
    st.lists(plausible_row, min_size=1, max_size=3).map(lambda rows: "# orders\n\n" + "\r\n".join(rows)),
    st.lists(order_row, min_size=0, max_size=6).map("\n".join),
    st.lists(order_row, max_size=4).map(lambda rows: "pickup_row,pickup_col,drop_row,drop_col,release\n" + "\n".join(rows)),
    st.text(alphabet="0123,#-\n\r\" ", max_size=60),
    raw_bytes,
)


def _config_keys() -> list[str]:
    from separ_jax.config import TrainConfig, flatten

    return sorted(flatten(TrainConfig()))


toml_value = st.one_of(
    st.booleans(), st.integers(-2**63, 2**63 - 1), st.integers(-3, 3),
    st.sampled_from(["nan", "inf", "-inf", "1e308", "0.0", "-0.0", "1e-320", '"warehouse_tiny"', '"x"', '""', "[]",
                     "[1, 2]", '["a"]', "{}", "{a = 1}", "1979-05-27", "07:32:00", "1979-05-27T07:32:00Z", '"\\u0000"',
                     '"smoke"', '"tiny"', '"mapf"', "1_000", "0x10"]),
    st.floats().map(repr),
)


@st.composite
def toml_text(draw):
    kind = draw(st.integers(0, 7))
    if kind == 0:
        return draw(st.one_of(st.text(alphabet="[]=.\"'a1 \n#", max_size=50), raw_bytes))
    keys = draw(st.lists(st.one_of(st.sampled_from(_config_keys()), st.sampled_from(["env.agents", "env.episode_steps"]),
                                   st.text(alphabet="abz._", min_size=1, max_size=8)), max_size=4, unique=True))
    lines = []
    for key in keys:
        value = draw(toml_value)
        value = value if isinstance(value, str) else json.dumps(value)
        quoted = ".".join(f'"{part}"' if not part or not part.replace("_", "").isalnum() else part for part in key.split("."))
        lines.append(f"{quoted} = {value}")
    return "\n".join(lines) + "\n"


def _smoke_meta() -> dict:
    from separ_jax.config import PRESETS, TrainConfig, apply_overrides, flatten

    return flatten(apply_overrides(TrainConfig(), PRESETS["smoke"]))


json_value = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(), st.text(max_size=8)),
                          lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                  st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                          max_leaves=6)


@st.composite
def checkpoint_bytes(draw):
    """Bytes of a file built like separ_jax/checkpoint.py's (msgpack of format, meta JSON,
    leaves) with fuzzed metadata: mutations of a real (smoke) config, fuzzed iterations, odd
    JSON, a wrong format tag or leaves, and raw bytes."""
    from flax import serialization

    from separ_jax.checkpoint import FORMAT

    kind = draw(st.integers(0, 9))
    if kind == 0:
        return draw(raw_bytes)
    config = _smoke_meta()
    for key in draw(st.lists(st.sampled_from(sorted(config)), max_size=3, unique=True)):
        config[key] = draw(st.one_of(json_value, st.sampled_from([0, -1, 2**31, 2**63, 1e300, "warehouse_tiny", "tiny"])))
    for key in draw(st.lists(st.text(alphabet="abcenv._", min_size=1, max_size=8), max_size=2)):
        config[key] = draw(json_value)
    meta = {"iteration": draw(st.one_of(st.integers(-2, 3), json_value)),
            "config": config if kind > 2 else draw(json_value)}
    if kind == 1:
        meta = draw(json_value)
    meta_text = json.dumps(meta, allow_nan=True) if kind != 2 else draw(st.text(max_size=20))
    leaves = {} if kind < 8 else draw(st.one_of(json_value, st.dictionaries(st.sampled_from(["0", "1", "x"]),
                                                                            st.one_of(json_value, st.just(np.zeros(2))))))
    payload = {"format": FORMAT if kind != 9 else draw(json_value), "meta": meta_text, "leaves": leaves}
    try:
        return serialization.msgpack_serialize(payload)
    except Exception:  # an unserialisable fuzzed leaf: fall back to a plain payload
        return serialization.msgpack_serialize({"format": FORMAT, "meta": meta_text, "leaves": {}})


# ------------------------------------------------------------------------------ the tests
@pytest.mark.parametrize("budget", BUDGETS)
def test_map_text_files(budget, tmp_path, capsys):
    @fuzz(30 * budget)
    @given(data=st.one_of(grid_text, raw_bytes), suffix=st.sampled_from([".txt", ".txt", ".map", ".yaml", ""]),
           movingai=movingai_text(), use_movingai=st.booleans())
    def check(data, suffix, movingai, use_movingai):
        if use_movingai and suffix == ".map":
            data = movingai
        path = write(tmp_path, suffix or ".txt", data)
        argv = ["map-info", path]
        if suffix == ".yaml":
            argv = ["map-info", f"{path}:room"]
        assert_contract(capsys, argv + ["--json"])

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_npy_arrays(budget, tmp_path, capsys):
    @fuzz(25 * budget)
    @given(array=npy_arrays, garbage=st.one_of(st.none(), raw_bytes))
    def check(array, garbage):
        path = os.path.join(str(tmp_path), f"a{next(_names)}.npy")
        if garbage is not None:
            with open(path, "wb") as f:
                f.write(garbage)
        else:
            np.save(path, array, allow_pickle=False)
        assert_contract(capsys, ["map-info", path, "--json"])

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_scenario_yaml(budget, tmp_path, capsys):
    @fuzz(12 * budget)
    @given(scenario=scenario_yaml(), maps=maps_yaml, agents=st.sampled_from(["1", "2", "3"]),
           task=st.sampled_from(["mapf", "lmapf", "mapd"]), name=st.sampled_from(["room", "other", ""]))
    def check(scenario, maps, agents, task, name):
        folder = tmp_path / f"s{next(_names)}"
        folder.mkdir()
        (folder / "maps.yaml").write_text(maps)
        path = write(folder, "-scenarios.yaml", scenario)
        assert_contract(capsys, ["demo", "--scenario", path, "--scenario-map", name, "--agents", agents,
                                 "--task", task, "--steps", "2", "--batch", "1", "--json"])

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_orders_csv(budget, tmp_path, capsys):
    room = write(tmp_path, ".txt", ROOM)

    @fuzz(15 * budget)
    @given(text=orders_csv)
    def check(text):
        path = write(tmp_path, ".csv", text)
        assert_contract(capsys, ["demo", "--map", room, "--orders", path, "--agents", "1", "--steps", "2",
                                 "--batch", "1", "--json"])

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_toml_configs(budget, tmp_path, capsys):
    @fuzz(40 * budget)
    @given(text=toml_text(), preset=st.sampled_from(["smoke", "demo"]))
    def check(text, preset):
        path = write(tmp_path, ".toml", text)
        assert_contract(capsys, ["train", "--preset", preset, "--config", path, "--print-config"])

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_checkpoint_metadata(budget, tmp_path, capsys):
    @fuzz(15 * budget)
    @given(data=checkpoint_bytes())
    def check(data):
        path = write(tmp_path, ".msgpack", data)
        # No arrays in the file: a checkpoint that passes every metadata check still stops at
        # the shape check, so nothing is ever rolled out.
        status = assert_contract(capsys, ["eval", "--checkpoint", path, "--map", "warehouse_tiny", "--agents", "1",
                                          "--steps", "2", "--episodes", "1", "--json"])
        assert status == 2

    check()


COUNT_FLAGS = {
    # command: (the flags holding counts, argv that makes an in-range run stop at a missing map)
    "eval": (["--agents", "--steps", "--seed", "--episodes", "--max-goal-cells"], ["--policy", "expert"]),
    "demo": (["--agents", "--steps", "--seed", "--batch", "--max-goal-cells"], []),
    "render": (["--agents", "--steps", "--seed", "--fov", "--cell", "--trail", "--max-goal-cells"], ["--out", "{tmp}/x.gif"]),
}
count_value = st.one_of(st.integers(-3, 3), st.integers(-2**80, 2**80), st.sampled_from(
    [2**15, 2**15 + 1, 10**7, 10**7 + 1, 2**31, 2**32 - 1, 2**32, 4096, 4097, 255, 257, 64, 65, 1000, 1001, 2**24 + 1]))


@pytest.mark.parametrize("budget", BUDGETS)
def test_count_arguments(budget, tmp_path, capsys):
    missing = os.path.join(str(tmp_path), "missing.txt")

    @fuzz(40 * budget)
    @given(command=st.sampled_from(sorted(COUNT_FLAGS)), data=st.data())
    def check(command, data):
        flags, base = COUNT_FLAGS[command]
        chosen = data.draw(st.lists(st.sampled_from(flags), min_size=1, max_size=3, unique=True))
        argv = [command, "--map", missing, "--agents", "2", "--steps", "2"]
        argv += [a.replace("{tmp}", str(tmp_path)) for a in base]
        for flag in chosen:
            argv += [flag, str(data.draw(count_value))]
        # Every run stops at a one-line error: out of range, or (in range) the missing map.
        assert assert_contract(capsys, argv) == 2

    check()


@pytest.mark.parametrize("budget", BUDGETS)
def test_model_info_counts(budget, capsys):
    @fuzz(10 * budget)
    @given(agents=count_value, fov=st.one_of(st.none(), count_value, st.sampled_from([5, 7, 9, 253, 255])))
    def check(agents, fov):
        argv = ["model-info", "--preset", "tiny", "--agents", str(agents), "--json"]
        assert_contract(capsys, argv + ([] if fov is None else ["--fov", str(fov)]))

    check()
