"""Model config presets and validation, parameter counts, analytic FLOPs, ``separ model-info``."""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from env.errors import InputError
from separ_jax.commands import model_info
from separ_jax.model import (
    PRESETS,
    SeparModel,
    flops_per_agent_step,
    index_order,
    make_config,
    param_counts,
)
from separ_jax.model.network import SeparNetwork


def shapes(cfg):
    return jax.eval_shape(SeparModel(cfg).init, jax.random.PRNGKey(0))


def test_presets_exist_and_are_hashable():
    assert {"tiny", "small", "paper"} <= set(PRESETS)
    paper = PRESETS["paper"]
    widths = (paper.d_model, paper.n_heads, paper.n_encoder_blocks, paper.n_decoder_blocks)
    assert widths == (64, 1, 1, 1)  # MAT's public defaults
    assert hash(make_config("tiny")) == hash(make_config("tiny"))
    assert SeparModel(make_config("tiny")) == SeparModel(make_config("tiny"))


@pytest.mark.parametrize("overrides,match", [
    ({"fov": 10}, "odd"),
    ({"fov": 3}, "too small"),
    ({"d_model": 30, "n_heads": 4}, "divisible"),
    ({"conv_channels": (8,)}, "conv_channels"),
    ({"lstm_dim": 0}, "lstm_dim"),
    ({"no_such_key": 1}, "unknown model config key 'no_such_key'"),
])
def test_bad_configs_raise_one_line_input_errors(overrides, match):
    with pytest.raises(InputError, match=match) as err:
        make_config("tiny", **overrides)
    assert "\n" not in str(err.value)


def test_unknown_preset():
    with pytest.raises(InputError, match="unknown model preset 'huge'"):
        make_config("huge")


def test_param_counts_by_part():
    cfg = make_config("tiny", fov=5)
    counts = param_counts(shapes(cfg))
    leaves = jax.tree_util.tree_leaves(shapes(cfg))
    assert counts["total"] == sum(int(np.prod(x.shape)) for x in leaves)
    assert counts["total"] == counts["features"] + counts["encoder"] + counts["decoder"]
    # the decoder's action embedding has no bias: Linear(A+1 -> d, bias=False)
    emb = shapes(cfg)["params"]["decoder"]["action_embed"]
    assert set(emb) == {"kernel"} and emb["kernel"].shape == (6, cfg.d_model)
    # the field of view only changes the last conv's kernel (feature extractor)
    wide = param_counts(shapes(cfg.replace(fov=11)))
    assert wide["encoder"] == counts["encoder"] and wide["decoder"] == counts["decoder"]
    c2, f = cfg.conv_channels[1], cfg.feature_dim
    assert wide["features"] - counts["features"] == (2 * 2 - 1 * 1) * c2 * f


def test_init_is_deterministic_and_agent_count_free():
    model = SeparModel(make_config("tiny", fov=5))
    a, b = model.init(jax.random.PRNGKey(3)), model.init(jax.random.PRNGKey(3))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other_n = jax.eval_shape(lambda k: model.init(k, 7), jax.random.PRNGKey(3))
    assert jax.tree_util.tree_map(lambda x: x.shape, other_n) == jax.tree_util.tree_map(
        lambda x: x.shape, a)
    head = a["params"]["decoder"]["head"]["fc2"]["kernel"]
    assert float(jnp.abs(head).max()) < 0.05  # small orthogonal gain on the policy head


def test_feature_flops_by_hand():
    cfg = make_config("tiny", fov=5)  # conv (8, 16), F = L = 32
    by_hand = (2 * 25 * 9 * 13 * 8 + 2 * (2 * 25 * 9 * 8 * 8)  # VGG block 1 on 5x5
               + 2 * 4 * 9 * 8 * 16 + 2 * (2 * 4 * 9 * 16 * 16)  # VGG block 2 on 2x2
               + 2 * 1 * 16 * 32  # last conv, 1x1 kernel after pools
               + 2 * (2 * 32 * 32)  # two FC layers
               + 2 * (32 + 32) * 4 * 32)  # LSTM gates
    assert flops_per_agent_step(cfg, 8).features == by_hand == 171984


def test_attention_flops_scale_with_agents():
    cfg = make_config("tiny")
    f1, f2 = flops_per_agent_step(cfg, 64), flops_per_agent_step(cfg, 128)
    assert f1.features == f2.features
    assert f2.encoder - f1.encoder == cfg.n_encoder_blocks * 4 * 64 * cfg.d_model
    assert f2.decoder - f1.decoder == cfg.n_decoder_blocks * 2 * 4 * 32 * cfg.d_model
    assert f1.decoder < f1.decoder_cached_executed < f1.decoder_full_recompute_executed
    assert f1.total == f1.features + f1.encoder + f1.decoder


def test_flops_agree_with_xla_cost_analysis(monkeypatch):
    """XLA's count skips zero-padding taps and adds elementwise ops, so only the order of
    magnitude must agree: within [0.6, 1.5] of ours for each part. Counted on the convolution
    form of the CNN (``layers.xla_conv2d``): ours is the model's arithmetic, not the extra
    multiply-adds of the banded matmuls that compute it on CPU."""
    from separ_jax.model import layers

    monkeypatch.setattr(layers, "conv2d", layers.xla_conv2d)
    cfg = make_config("tiny", fov=7)
    model = SeparModel(cfg)
    params = shapes(cfg)  # abstract: lowering needs no values
    n = 16
    arr = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)

    def xla(fn, *args):
        cost = jax.jit(fn).lower(params, *args).compile().cost_analysis()
        return (cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"] / n

    ours = flops_per_agent_step(cfg, n)
    mask = jnp.ones((1, n), bool)
    feats = xla(lambda p, o: model.network.apply(p, o, method=SeparNetwork.embed),
                arr(1, n, 13, 7, 7))
    enc = xla(lambda p, z: model.network.apply(p, z, mask, method=SeparNetwork.encode),
              arr(1, n, cfg.lstm_dim))
    dec = xla(lambda p, r: model.decode_teacher_forced(p, r, mask, index_order(1, n),
                                                       jnp.zeros((1, n), jnp.int32)),
              arr(1, n, cfg.d_model))
    lstm = 2 * (cfg.feature_dim + cfg.lstm_dim) * 4 * cfg.lstm_dim  # not in the embed part
    for got, want in ((feats, ours.features - lstm), (enc, ours.encoder),
                      (dec, ours.decoder_cached_executed)):  # TF pass: full N x N scores
        assert 0.6 <= got / want <= 1.5, (got, want)


def run_cli(argv):
    parser = argparse.ArgumentParser()
    model_info.register(parser.add_subparsers())
    args = parser.parse_args(["model-info", *argv])
    return args.run(args)


def test_model_info_json(capsys):
    assert run_cli(["--preset", "tiny", "--fov", "5", "--agents", "32", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["params"] == param_counts(shapes(make_config("tiny", fov=5)))
    assert info["flops_per_agent_step"]["n_agents"] == 32
    assert info["flops_per_agent_step"]["features"] == 171984
    assert info["config"]["fov"] == 5


def test_model_info_text(capsys):
    assert run_cli(["--preset", "small"]) == 0
    out = capsys.readouterr().out
    for word in ("features", "encoder", "decoder", "total", "N = 64"):
        assert word in out


@pytest.mark.parametrize("argv,match", [
    (["--preset", "nope"], "unknown model preset"),
    (["--fov", "8"], "odd"),
    (["--agents", "0"], "--agents"),
])
def test_model_info_bad_input(argv, match):
    with pytest.raises(InputError, match=match):
        run_cli(argv)


def test_training_memory_estimate_by_part():
    """Known structure of the estimate: the rollout buffer is linear in B x T x N, the
    activations in the minibatch size, remat removes the CNN activations but the observations,
    and the attention term makes activations per agent-step grow with N."""
    from separ_jax.model.memory import cnn_activation_words, per_agent_step_words, training_memory

    cfg = make_config("tiny", fov=11)
    base = training_memory(cfg, agents=64, num_envs=8, rollout_steps=32, minibatches=2, num_params=1000)
    double = training_memory(cfg, agents=64, num_envs=16, rollout_steps=32, minibatches=2, num_params=1000)
    assert double["rollout_buffer_gb"] == pytest.approx(2 * base["rollout_buffer_gb"])
    assert double["minibatch_activations_gb"] == pytest.approx(2 * base["minibatch_activations_gb"])
    halves = training_memory(cfg, agents=64, num_envs=8, rollout_steps=32, minibatches=4, num_params=1000)
    assert halves["minibatch_activations_gb"] == pytest.approx(base["minibatch_activations_gb"] / 2)
    # bfloat16 observation (13 x 11 x 11 x 2 bytes) + 18 words per stored agent-step.
    assert base["rollout_buffer_gb"] == pytest.approx(64 * 8 * 32 * (13 * 121 * 2 + 72) / 1e9)
    assert cnn_activation_words(cfg, remat=True) == 13 * 121
    assert cnn_activation_words(cfg, remat=False) > 5 * cnn_activation_words(cfg, remat=True)
    assert per_agent_step_words(cfg, 512, False) - per_agent_step_words(cfg, 64, False) == (
        cfg.n_heads * (512 - 64) * (cfg.n_encoder_blocks + 2 * 2 * cfg.n_decoder_blocks))
    assert base["train_memory_gb"] == pytest.approx(base["runtime_gb"] + base["parameters_gb"] + base["slack"] * (
        base["rollout_buffer_gb"] + base["minibatch_activations_gb"]))


def test_model_info_reports_training_memory(capsys):
    argv = ["--preset", "tiny", "--agents", "512", "--batch", "8", "--steps", "32", "--json"]
    assert run_cli(argv) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["train_memory"]["agents"] == 512 and info["train_memory"]["batch"] == 8
    assert run_cli(argv + ["--remat"]) == 0
    assert json.loads(capsys.readouterr().out)["train_memory_gb"] < info["train_memory_gb"]
    # The 8 GB goal for tiny at N = 512: with the CNN rematerialised and 8 minibatches.
    assert run_cli(argv + ["--remat", "--minibatches", "8"]) == 0
    assert json.loads(capsys.readouterr().out)["train_memory_gb"] < 8.0
    assert run_cli(["--preset", "tiny", "--agents", "64"]) == 0
    assert "training memory (estimate) at N = 64, B = 8, T = 32" in capsys.readouterr().out


@pytest.mark.parametrize("argv,match", [
    (["--batch", "0"], "--batch"),
    (["--steps", "0"], "--steps"),
    (["--batch", "6", "--minibatches", "4"], "must divide --batch 6"),
])
def test_model_info_bad_memory_arguments(argv, match):
    with pytest.raises(InputError, match=match):
        run_cli(argv)
