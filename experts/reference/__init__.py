"""Readable, slow Python/numpy references of the jittable planners.

:mod:`experts.reference.pibt` (PIBT) and :mod:`experts.reference.lacam` (LaCAM, and PIBT with
lacam3's swap) are written from the algorithms, independently of the JAX code. The tests pin
:mod:`experts.pibt`, :mod:`experts.lacam` and :mod:`experts.pibt_swap` to them (same actions,
plans and counters on the same inputs); ``benchmarks/expert_throughput.py`` times the JAX PIBT
against the numpy one. Plain numpy: importing them imports no JAX.
"""
