"""The SePar network (SPEC §5): observation feature extractor + Multi-Agent Transformer.

Modules, one job each:
  config            :class:`ModelConfig` and the ``tiny`` / ``small`` / ``paper`` presets
  layers            MAT's orthogonal initialisation, the block MLP and output heads
  feature_extractor CNN (two VGG blocks + conv) + FC + LSTM, per agent
  attention         masked multi-head attention, split for key/value caching
  encoder           MAT encoder: ô and per-agent values
  decoder           MAT decoder blocks, parallel and one-position forms
  network           the flax module holding all parameters
  decoding          cached ``lax.scan`` decoding, teacher-forced pass, full-recompute baseline
  geometry          the grid side of decoding: bound predecessor features, the decoding shield
  order             decoding orders and position <-> agent layout maps
  types             named containers (:class:`ActOutput`, :class:`EvalOutput`, ...)
  flops             parameter counts and analytic FLOPs per agent-step
  api               :class:`SeparModel`, the entry point for training and evaluation
"""

from separ_jax.model.api import SeparModel
from separ_jax.model.config import (
    NOOP,
    NUM_ACTIONS,
    OBS_CHANNELS,
    PRESETS,
    ModelConfig,
    make_config,
)
from separ_jax.model.flops import FlopsBreakdown, flops_per_agent_step, param_counts
from separ_jax.model.order import (
    index_order,
    inverse_order,
    is_permutation,
    priority_order,
    random_order,
    to_agents,
    to_positions,
)
from separ_jax.model.types import (
    ActOutput,
    DecodeOutput,
    EncodeOutput,
    EvalOutput,
    FeatureOutput,
    LSTMCarry,
)

__all__ = [
    "ActOutput", "DecodeOutput", "EncodeOutput", "EvalOutput", "FeatureOutput", "FlopsBreakdown",
    "LSTMCarry", "ModelConfig", "NOOP", "NUM_ACTIONS", "OBS_CHANNELS", "PRESETS", "SeparModel",
    "flops_per_agent_step", "index_order", "inverse_order", "is_permutation", "make_config",
    "param_counts", "priority_order", "random_order", "to_agents", "to_positions",
]
