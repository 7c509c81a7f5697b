"""Training config: presets, TOML, --set overrides, round trip, one-line errors, the env section."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tomllib

import pytest

from env import types as env_types
from env.errors import InputError
from env.types import EnvConfig
from separ_jax.cli import build_parser, main
from separ_jax.config import (ALIASES, CHOICES, EnvSettings, TrainConfig, flatten, from_dict, load_toml,
                              resolve_config, to_toml)
from separ_jax.model.config import PRESETS as MODEL_PRESETS

ENV_FIELDS = [f for f in dataclasses.fields(EnvConfig)]


def _other_value(field: dataclasses.Field):
    """A valid value of an EnvConfig field that differs from the training default (as --set text)."""
    default = getattr(EnvSettings(), field.name)
    key = f"env.{field.name}"
    if key in CHOICES:
        return next(c for c in CHOICES[key] if c != default)
    if isinstance(default, bool):
        return not default
    if isinstance(default, int):
        return default + 3
    if isinstance(default, float):
        return default / 2 if default else 0.5
    raise AssertionError(f"no test value for env.{field.name} ({type(default).__name__}): extend _other_value")


def test_presets_and_overrides_compose(tmp_path):
    cfg_file = tmp_path / "c.toml"
    cfg_file.write_text('num_envs = 4\n[ppo]\nlr = 0.001\n[env]\nmap = "warehouse_small"\n')
    cfg = resolve_config("smoke", str(cfg_file), ["ppo.lr=3e-4", "env.num_agents=6", "loss.order=random"])
    assert cfg.iterations == 2 and cfg.model.preset == "tiny"  # from the preset
    assert cfg.num_envs == 4 and cfg.env.map == "warehouse_small"  # from the file
    assert cfg.ppo.lr == 3e-4 and cfg.env.num_agents == 6 and cfg.loss.order == "random"  # --set wins


def test_follower_preset_is_separ_on_followers_observation_by_rl_alone():
    cfg = resolve_config("follower")
    assert cfg.model.observation == "follower" and cfg.model.model_config(cfg.env.fov).input_planes == (0, 3, 6)
    assert cfg.loss.rl_weight == 1.0 and cfg.loss.bc_weight == 0.0 == cfg.loss.bc_weight_final
    assert resolve_config("demo").model.observation == "full"
    with pytest.raises(InputError, match="model.observation"):
        resolve_config("demo", None, ["model.observation=partial"])


def test_toml_round_trip(tmp_path):
    cfg = resolve_config("demo", None, ["env.map=a \"quoted\" path.map", "ppo.clip=0.1"])
    path = tmp_path / "config.toml"
    path.write_text(to_toml(cfg))
    assert from_dict(load_toml(str(path))) == cfg


def test_every_field_is_reachable_by_set():
    flat = flatten(TrainConfig())
    assert "ppo.lr" in flat and "env.fov" in flat and "loss.bc_source" in flat and "env.map" in flat


def test_every_env_config_field_is_a_key(capsys, tmp_path):
    """Each EnvConfig field is ``env.FIELD``: settable by --set, shown by --print-config, round-tripped."""
    overrides = {f"env.{f.name}": _other_value(f) for f in ENV_FIELDS}
    cfg = resolve_config("demo", None, [f"{k}={v}" for k, v in overrides.items()])
    for key, value in overrides.items():
        assert getattr(cfg.env, key[4:]) == value, key
    assert from_dict(flatten(cfg)) == cfg
    path = tmp_path / "config.toml"
    path.write_text(to_toml(cfg))
    assert from_dict(load_toml(str(path))) == cfg
    assert main(["train", *[a for k, v in overrides.items() for a in ("--set", f"{k}={v}")], "--print-config"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)["env"]
    assert set(printed) == {f.name for f in ENV_FIELDS} | {"map", "fov"}
    for key, value in overrides.items():
        assert printed[key[4:]] == value, key


def test_env_config_of_the_training_config():
    """``config.env.env_config()`` is the plain EnvConfig; the demo's is the one training always used."""
    cfg = resolve_config("demo", None, ["env.step_penalty=-0.1", "env.order_rate=0.25", "env.initial_orders=4"])
    env_cfg = cfg.env.env_config()
    assert type(env_cfg) is EnvConfig
    assert dataclasses.asdict(env_cfg) == {f.name: getattr(cfg.env, f.name) for f in ENV_FIELDS}
    assert (env_cfg.step_penalty, env_cfg.order_rate, env_cfg.initial_orders) == (-0.1, 0.25, 4)
    assert TrainConfig().env.env_config() == EnvConfig(num_agents=8, max_steps=128)
    smoke = resolve_config("smoke", None, None).env.env_config()
    assert (smoke.num_agents, smoke.max_steps) == (4, 16)


def test_old_env_key_names_are_aliases(tmp_path):
    assert ALIASES == {"env.agents": "env.num_agents", "env.episode_steps": "env.max_steps", "model": "model.preset"}
    cfg = resolve_config("demo", None, ["env.agents=6", "env.episode_steps=40"])
    assert (cfg.env.num_agents, cfg.env.max_steps) == (6, 40)
    # A run directory's config.toml from before the rename, and its checkpoint metadata.
    old = tmp_path / "config.toml"
    old.write_text('iterations = 3\n[env]\nmap = "warehouse_tiny"\nagents = 4\nepisode_steps = 16\nfov = 11\n')
    from_file = from_dict(load_toml(str(old)))
    assert (from_file.env.num_agents, from_file.env.max_steps, from_file.iterations) == (4, 16, 3)
    meta = {k: v for k, v in flatten(from_file).items() if k not in ("env.num_agents", "env.max_steps")}
    meta.update({"env.agents": 4, "env.episode_steps": 16})
    for new_key in ("env.step_penalty", "env.collision_penalty", "env.order_rate", "env.initial_orders"):
        meta.pop(new_key)  # written before these were keys: their defaults are what training used
    assert from_dict(meta) == from_file
    # New names are written; the old ones never are.
    text = to_toml(from_file)
    assert "num_agents = 4" in text and "max_steps = 16" in text
    assert "agents =" not in text.replace("num_agents =", "") and "episode_steps" not in text
    assert "env.agents" not in flatten(from_file) and "env.episode_steps" not in flatten(from_file)


def test_coordination_keys_and_what_an_older_run_meant():
    cfg = resolve_config("demo", None, ["model.bind=true", "model.shield=false", "loss.advantage=joint",
                                        "loss.order=commit", "ppo.value_norm=true"])
    assert (cfg.model.bind, cfg.model.shield, cfg.loss.advantage, cfg.loss.order, cfg.ppo.value_norm) == (
        True, False, "joint", "commit", True)
    model = cfg.model.model_config(cfg.env.fov)
    assert (model.bind, model.shield, model.fov) == (True, False, cfg.env.fov)
    assert resolve_config("demo", None, ["model=small"]).model.preset == "small"  # the old key names the preset
    with pytest.raises(InputError, match="loss.advantage must be one of per_agent, joint"):
        resolve_config("demo", None, ["loss.advantage=team"])
    with pytest.raises(InputError, match="model.bind must be bool"):
        resolve_config("demo", None, ["model.bind=maybe"])
    # A checkpoint's metadata from before these keys: the behaviour of then, whatever the defaults.
    meta = {k: v for k, v in flatten(TrainConfig()).items()
            if k not in ("model.bind", "model.shield", "loss.advantage", "ppo.value_norm", "model.preset")}
    meta["model"] = "tiny"
    old = from_dict(meta)
    assert (old.model.preset, old.model.bind, old.model.shield, old.loss.advantage, old.ppo.value_norm) == (
        "tiny", False, False, "joint", False)
    assert from_dict(flatten(cfg)) == cfg  # a new run's metadata reads back as written


def test_resume_reads_an_old_run_directory(tmp_path, capsys):
    (tmp_path / "config.toml").write_text('[env]\nagents = 5\nepisode_steps = 24\n')
    assert main(["train", "--resume", "--out", str(tmp_path), "--print-config"]) == 0
    printed = tomllib.loads(capsys.readouterr().out)["env"]
    assert (printed["num_agents"], printed["max_steps"]) == (5, 24)


def test_choice_lists_are_the_env_constants():
    assert CHOICES["env.task"] is env_types.TASKS
    assert CHOICES["env.collision"] is env_types.COLLISION_RULES
    assert CHOICES["env.reward_mode"] is env_types.REWARD_MODES
    assert CHOICES["env.goal_reward"] is env_types.GOAL_REWARDS
    assert CHOICES["model.preset"] == tuple(MODEL_PRESETS)
    # The commands' --task/--collision take the same lists.
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    for name in ("demo", "eval", "render"):
        actions = {a.dest: a for a in commands[name]._actions}
        assert tuple(actions["task"].choices) == env_types.TASKS, name
        assert tuple(actions["collision"].choices) == env_types.COLLISION_RULES, name


def test_building_the_parser_does_not_import_jax():
    """The choice lists are read lazily: ``separ --help`` and argument errors stay instant."""
    code = "import sys; from separ_jax.cli import build_parser; build_parser(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["ppo.lrr=1"], "unknown config key 'ppo.lrr' (did you mean ppo.lr?)"),
        (["ppo.lr=fast"], "ppo.lr must be float"),
        (["env.num_agents=2.5"], "env.num_agents must be int"),
        (["env.agents=2.5"], "env.num_agents (given as env.agents) must be int"),
        (["env.agnts=3"], "unknown config key 'env.agnts' (did you mean env.num_agents?)"),
        # EnvConfig's own checks, restated with the key.
        (["env.task=sorting"], "config: env.task 'sorting' is not one of mapf, lmapf, mapd"),
        (["env.collision=bounce"], "config: env.collision 'bounce'"),
        (["env.num_agents=0"], "config: env.num_agents must be a positive integer"),
        (["env.agents=0"], "config: env.num_agents must be a positive integer"),
        (["env.max_steps=-1"], "config: env.max_steps must be a positive integer"),
        (["env.reward_alpha=1.5"], "config: env.reward_alpha must be in [0, 1]"),
        (["env.order_rate=-1"], "config: env.order_rate must be >= 0"),
        (["env.initial_orders=-2"], "config: env.initial_orders must be >= 0"),
        (["env.step_penalty=cheap"], "env.step_penalty must be float"),
        (["ppo.gamma=1.5"], "ppo.gamma must be in [0, 1]"),
        (["env.fov=10"], "env.fov must be odd"),
        (["num_envs=3"], "divisible by ppo.minibatches"),
        (["loss.rl_weight=0", "loss.bc_weight=0", "loss.bc_weight_final=0"], "nothing to learn"),
        (["noequals"], "expected key=value"),
        # Every float key must be finite, the env's included, before any range check runs.
        (["ppo.lr=inf"], "config: ppo.lr must be a finite float, got inf"),
        (["ppo.max_grad_norm=nan"], "config: ppo.max_grad_norm must be a finite float, got nan"),
        (["ppo.lr=1e400"], "config: ppo.lr must be a finite float, got inf"),
        (["env.reward_alpha=nan"], "config: env.reward_alpha must be a finite float"),
        (["env.step_penalty=-inf"], "config: env.step_penalty must be a finite float"),
    ],
)
def test_bad_overrides(overrides, message):
    with pytest.raises(InputError) as e:
        resolve_config("demo", None, overrides)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_unknown_preset_and_bad_file(tmp_path):
    with pytest.raises(InputError, match="unknown preset"):
        resolve_config("huge", None, None)
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo\nlr = 1\n")
    with pytest.raises(InputError, match="bad.toml: malformed TOML"):
        resolve_config("demo", str(bad), None)
    with pytest.raises(InputError, match="nope.toml: no such file"):
        resolve_config("demo", str(tmp_path / "nope.toml"), None)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe")
    with pytest.raises(InputError, match="binary.toml: not a UTF-8 text file"):
        resolve_config("demo", str(binary), None)
    for text, key in (("[ppo]\nlr = 1e400\n", "ppo.lr"), ("[ppo]\nclip = nan\n", "ppo.clip"),
                      ("[ppo]\nlr = 1" + "0" * 400 + "\n", "ppo.lr"), ("[env]\nstep_penalty = -inf\n", "env.step_penalty")):
        huge = tmp_path / "huge.toml"
        huge.write_text(text)
        with pytest.raises(InputError, match=f"config: {key} must be a finite float"):
            resolve_config("demo", str(huge), None)
    # A huge but finite value is a valid float (what tests/test_train.py provokes non-finite updates with).
    assert resolve_config("demo", None, ["ppo.lr=1e30"]).ppo.lr == 1e30


@pytest.mark.parametrize("argv", [["--set", "ppo.lrr=1"], ["--preset", "nope"], ["--set", "env.fov=4"],
                                  ["--set", "env.num_agents=0"], ["--set", "env.reward_mode=selfish"]])
def test_cli_bad_config_is_one_line_exit_2(capsys, argv):
    status = main(["train", *argv])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and err.startswith("separ: error: ")


def test_cli_print_config(capsys):
    assert main(["train", "--preset", "smoke", "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "iterations = 2" in out and "[ppo]" in out
