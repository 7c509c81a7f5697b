"""The project's benchmarks: one script per measurement, and the paper's experiments.

Each script measures one thing (the planners on the POGEMA mazes, the expert's throughput, the
environment's speed, inference and training throughput, learning curves...), prints a table or,
with ``--json``, one JSON object, and records the machine it ran on (:mod:`.machine_info`);
``benchmarks/RESULTS.md`` holds the measured numbers. Run one from the repository root, as a
script or as a module (the same flags; ``--help`` lists them)::

    python benchmarks/pogema_suite.py --agents 8 --maps 4
    python -m benchmarks.pogema_suite --agents 8 --maps 4
    python -m benchmarks.paper throughput --quick      # the paper's experiments (:mod:`.paper`)

The scripts import the project and each other as packages (``from benchmarks.machine_info import
machine``): the project's editable install (``pip install -e .``) provides ``benchmarks`` beside
``env``, ``experts`` and ``separ_jax``.
"""
