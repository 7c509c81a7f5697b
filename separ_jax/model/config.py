"""Size configuration of the SePar network: one frozen dataclass and its named presets.

::

    cfg = make_config("small", fov=7, shield=True)   # a preset with field overrides
    cfg = cfg.replace(bind=True)                     # validated copy

The paper fixes the network's *shape* but no widths; :data:`PRESETS` write our choices down.
Every preset accepts any odd field of view ``fov >= 5`` (two floor-mode 2×2 max-pools must
leave at least one cell; the last conv covers the remaining ``fov//4`` square, so x0 is a vector
whatever ``fov`` is). Bad values raise :class:`env.errors.InputError` naming the field.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from env.errors import InputError
from env.observation import NUM_CHANNELS

OBS_CHANNELS = NUM_CHANNELS
"""Observation planes per agent: :data:`env.observation.NUM_CHANNELS` (SPEC §3.6)."""

# The env owns the action encoding (0 NOOP, 1 LEFT, 2 RIGHT, 3 UP, 4 DOWN); padded agents get NOOP.
from env.types import NOOP, NUM_ACTIONS  # noqa: E402


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Widths and depths of the SePar network (frozen, hashable: usable as a jit static).

    Attributes:
      fov: side ``m`` of the square observation window (odd, >= 5).
      obs_channels: observation planes per agent (``NUM_CHANNELS``, SPEC §3.6).
      num_actions: size of the discrete action space (5).
      conv_channels: output channels of the two VGG blocks (each: three 3×3 convs + 2×2 pool).
      feature_dim: width of x0 (output channels of the last conv) and of the two FC layers (x1).
      lstm_dim: LSTM hidden width = width of the per-agent embedding z_t.
      d_model: transformer width (MAT's ``n_embd``).
      n_heads: attention heads (``d_model`` must divide evenly).
      n_encoder_blocks: unmasked self-attention blocks in the MAT encoder.
      n_decoder_blocks: (causal self-attention + cross-attention) blocks in the MAT decoder.
      policy_head_gain: orthogonal-init gain of the last policy layer (small: near-uniform start).
      decode_unroll: ``lax.scan`` unroll factor of the autoregressive decoder (speed knob only).
      decoding: how acting finds the joint action (speed knob only, the same actions):
        ``scan`` (:func:`~separ_jax.model.decoding.decode_cached`) or ``jacobi``
        (:func:`~separ_jax.model.decoding.decode_jacobi`).
      observation: which observation planes the feature extractor reads: ``full`` (all
        ``obs_channels``) or ``follower`` (:data:`FOLLOWER_PLANES`, for the paper's
        SePar-Follower ablation). The model still takes ``[..., NUM_CHANNELS, m, m]``
        observations; ``follower`` drops the other planes before the first convolution, whose
        kernel then has 3 input channels.
      jacobi_max_passes: the most teacher-forced passes Jacobi decoding runs before it hands an
        unsettled joint action to the cached scan (same answer; bounds the worst case).
      bind: bound predecessor tokens (SPEC §5, :mod:`separ_jax.model.geometry`; needs the
        agents' grid positions). False = the paper's plain MAT decoder.
      bind_window: radius w of the bound tokens' window (``(2w+1)^2`` cells).
      shield: the decoding shield (SPEC §5, :mod:`separ_jax.model.geometry`), in decoding and
        in the teacher-forced pass alike (needs the agents' grid positions).
      remat: rematerialise the CNN in the backward pass of
        :meth:`SeparModel.features_sequence` (``jax.checkpoint``): the same values and
        gradients, less memory, one more CNN forward per gradient.
    """

    fov: int = 11
    obs_channels: int = OBS_CHANNELS
    num_actions: int = NUM_ACTIONS
    conv_channels: tuple[int, int] = (128, 256)
    feature_dim: int = 512
    lstm_dim: int = 512
    d_model: int = 64
    n_heads: int = 1
    n_encoder_blocks: int = 1
    n_decoder_blocks: int = 1
    policy_head_gain: float = 0.01
    decode_unroll: int = 1
    decoding: str = "scan"
    jacobi_max_passes: int = 8
    observation: str = "full"
    bind: bool = False
    bind_window: int = 2
    shield: bool = False
    remat: bool = False

    def __post_init__(self):
        validate_config(self)

    @property
    def uses_geometry(self) -> bool:
        """Whether decoding reads the agents' grid positions (``bind`` or ``shield``)."""
        return self.bind or self.shield

    @property
    def input_planes(self) -> tuple[int, ...]:
        """The observation planes the CNN reads (indices into the ``obs_channels`` planes)."""
        if self.observation == "follower":
            return FOLLOWER_PLANES
        return tuple(range(self.obs_channels))

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.d_model // self.n_heads

    @property
    def pooled_size(self) -> int:
        """Spatial side left after the two floor-mode 2×2 pools (= the last conv's kernel)."""
        return (self.fov // 2) // 2

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with some fields changed (validated; unknown names raise InputError)."""
        return make_config(self, **changes)


DECODINGS = ("scan", "jacobi")
"""Values of :attr:`ModelConfig.decoding`."""

OBSERVATIONS = ("full", "follower")
"""Values of :attr:`ModelConfig.observation`."""

FOLLOWER_PLANES = (0, 3, 6)
"""Follower's observation (Skrynnik et al., 2024) within SPEC §3.6's planes: obstacles (0), the
other agents' positions (3) and the agent's own shortest path (6). Follower draws its
congestion-aware A* path into the obstacle plane; here it is the shared shortest path
(:func:`env.paths.predict_paths`) on a plane of its own."""


def validate_config(cfg: ModelConfig) -> None:
    """Raise :class:`InputError` (one line naming the field) if ``cfg`` cannot build a network."""
    if not isinstance(cfg.fov, int) or cfg.fov % 2 == 0:
        raise InputError(f"model fov={cfg.fov!r}: the field of view must be an odd integer")
    if cfg.fov < 5:
        raise InputError(
            f"model fov={cfg.fov}: too small, the two 2x2 max-pools need fov >= 5"
        )
    for name in ("obs_channels", "num_actions", "feature_dim", "lstm_dim", "d_model",
                 "n_heads", "n_encoder_blocks", "n_decoder_blocks", "decode_unroll", "jacobi_max_passes"):
        value = getattr(cfg, name)
        if not isinstance(value, int) or value < 1:
            raise InputError(f"model {name}={value!r}: must be a positive integer")
    if cfg.observation not in OBSERVATIONS:
        raise InputError(f"model observation={cfg.observation!r}: must be one of {', '.join(OBSERVATIONS)}")
    if cfg.observation == "follower" and cfg.obs_channels <= max(FOLLOWER_PLANES):
        raise InputError(f"model observation=follower reads planes {FOLLOWER_PLANES}: needs obs_channels "
                         f"> {max(FOLLOWER_PLANES)}, got {cfg.obs_channels}")
    if cfg.decoding not in DECODINGS:
        raise InputError(f"model decoding={cfg.decoding!r}: must be one of {', '.join(DECODINGS)}")
    for name in ("bind", "shield", "remat"):
        if not isinstance(getattr(cfg, name), bool):
            raise InputError(f"model {name}={getattr(cfg, name)!r}: must be true or false")
    if not isinstance(cfg.bind_window, int) or isinstance(cfg.bind_window, bool) or not 0 <= cfg.bind_window <= 8:
        raise InputError(f"model bind_window={cfg.bind_window!r}: must be an integer in 0..8")
    if (len(cfg.conv_channels) != 2
            or not all(isinstance(c, int) and c > 0 for c in cfg.conv_channels)):
        raise InputError(
            f"model conv_channels={cfg.conv_channels!r}: must be two positive integers"
        )
    if cfg.d_model % cfg.n_heads:
        raise InputError(
            f"model d_model={cfg.d_model} is not divisible by n_heads={cfg.n_heads}"
        )
    if not cfg.policy_head_gain > 0:
        raise InputError(f"model policy_head_gain={cfg.policy_head_gain!r}: must be > 0")


PRESETS: dict[str, ModelConfig] = {
    "tiny": ModelConfig(conv_channels=(8, 16), feature_dim=32, lstm_dim=32, d_model=32,
                        n_heads=2),
    "small": ModelConfig(conv_channels=(16, 32), feature_dim=64, lstm_dim=64, d_model=64,
                         n_heads=2),
    "paper": ModelConfig(),
}
"""Named configs. ``paper``: the paper's extractor (two VGG blocks of three 3×3 convs + max-pool,
one more conv, two FC layers, an LSTM) is PRIMAL/SCRIMP's, so it takes that lineage's widths
(128/256 conv channels, 512-wide x0 / FC / LSTM); the transformer keeps MAT's public defaults
(``n_embd=64, n_head=1, n_block=1``) and MAT's policy head gain 0.01. ``small``: a CPU-demo
size (the default ``separ train`` must learn within minutes on a laptop): 16/32 channels,
64-wide, 2 heads. ``tiny``: tests and smoke runs, 8/16 channels, 32-wide, 2 heads."""


def make_config(base: ModelConfig | str = "paper", **overrides: Any) -> ModelConfig:
    """A :class:`ModelConfig` from a preset name (or a config) with field overrides.

    Unknown preset or field names raise :class:`InputError` naming them; ``conv_channels`` may be
    given as any length-2 sequence.
    """
    if isinstance(base, str):
        if base not in PRESETS:
            raise InputError(
                f"unknown model preset {base!r} (known: {', '.join(sorted(PRESETS))})"
            )
        base = PRESETS[base]
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise InputError(
            f"unknown model config key {unknown[0]!r} (known: {', '.join(sorted(fields))})"
        )
    if "conv_channels" in overrides:
        overrides["conv_channels"] = tuple(overrides["conv_channels"])
    return dataclasses.replace(base, **overrides)
