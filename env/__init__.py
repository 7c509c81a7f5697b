"""The jittable grid environment for MAPF, lifelong MAPF and MAPD (SPEC §3).

Modules: :mod:`env.maps` (the ``GridMap`` type and map readers), :mod:`env.warehouse` (the
warehouse generator and presets), :mod:`env.map_specs` (``load_map``: a preset name or map
file to a ``GridMap``), :mod:`env.analysis` (distance tables, connectivity, corridors, PFCI),
:mod:`env.types` (config, params, state), :mod:`env.dynamics` (move resolution),
:mod:`env.tasks` (goal bookkeeping per task), :mod:`env.rewards` (rewards and reward modes),
:mod:`env.environment` (``reset`` / ``step``), :mod:`env.observation` (the per-agent view,
``NUM_CHANNELS`` planes).

Nothing is imported here, so ``import env.maps`` stays cheap (no jax) for map tools.
"""
