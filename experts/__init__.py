"""The jittable planners (PIBT, PIBT with swap, LaCAM) as rollout policies, baselines and
behaviour-cloning teachers, built by name through :mod:`experts.registry`."""
