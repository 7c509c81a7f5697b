"""The paper's experiments, one command each (SPEC §9)::

    python -m benchmarks.paper NAME [--quick] [--json] [--out DIR] [--checkpoint SPEC] ...

``NAME`` is one of

* ``throughput`` (:mod:`.throughput`): MAPD throughput vs agents (32-512) on warehouse_small and
  warehouse_large; SePar greedy, sampled, with the decoding shield the other way, PIBT, PIBT
  with swap, the ablations RL-only, BC-only and SePar-Follower (the shipped
  ``pretrained:MAP_rl_only`` / ``_bc_only`` / ``_follower``, or ``--policy NAME=[MAP=]SPEC``);
  ratios to PIBT and to PIBT with swap. The paper's Fig. mapd_results a, b.
* ``runtime`` (:mod:`.runtime`): per-step decision time vs agents, SePar and PIBT in one run, the
  fitted exponent. Fig. mapd_results c.
* ``ood`` (:mod:`.ood`): warehouse_huge, huge2, huge3, SePar normalised by PIBT on the same
  instances. Fig. ood.
* ``pogema`` (:mod:`.pogema`): POGEMA mazes one-shot (success, SoC) and lifelong (throughput),
  POGEMA's warehouse lifelong, PIBT (LaCAM one-shot) and SePar, with the published results.
  Fig. mapf_results and the appendix's full POGEMA figure.
* ``lmapf`` (:mod:`.lmapf`): lifelong MAPF at 600 agents on the League of Robot Runners small
  maps, PIBT, PIBT with swap, guided PIBT and the shipped SePar policy beside SILLM's published
  rows (not the paper's; the field's high-density yardstick).

Each writes ``NAME.json`` (the result object: ``experiment``, ``settings``, the policies,
``rows``, ``anchors``, ``paper``, ``machine``, ``wall_s``; each module's ``run`` documents its
rows), ``NAME.md`` (Markdown tables) and ``NAME.png`` (matplotlib, the optional extra
``separ-jax[plot]``; without it one line says so and the rest is written) into ``--out``
(default ``benchmarks/paper/``). ``--quick`` is about a CPU minute per experiment (few agent
counts, steps and maps); the default is the full setting. ``--json`` also prints the object.

The trained policy is ``--checkpoint SPEC`` (a run directory, a checkpoint or policy file, or
``pretrained:NAME``; :func:`separ_jax.policy_io.load_policy`); the defaults are the shipped
policies: ``pretrained:warehouse_small`` / ``pretrained:warehouse_large`` for the two maps of
``throughput`` (``--checkpoint MAP=SPEC`` sets one), ``pretrained:warehouse_small`` for
``runtime``, ``pretrained:warehouse_large`` for ``ood``, ``pretrained:mazes`` for ``pogema``
(``--checkpoint mazes=SPEC`` / ``warehouse=SPEC`` for one family). Bad input — an unknown
experiment, a count out of range, a checkpoint that does not load, a map that does not exist —
is one line ``paper: error: ...`` on stderr and exit status 2.
"""

EXPERIMENTS = ("throughput", "runtime", "ood", "pogema", "lmapf")
