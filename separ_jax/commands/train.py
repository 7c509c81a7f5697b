"""``separ train``: train a SePar policy (PPO + behaviour cloning) into a run directory.

With no arguments (and as the bare ``separ``) it runs the CPU demo (preset ``demo``: MAPD with
8 agents on ``warehouse_small``, the tiny model, mixed RL + BC, 60 iterations; about 4.5 minutes on
a 2-core CPU, 98.9% of PIBT) into ``runs/demo-<time>`` and ends with the greedy policy against the PIBT expert
on the same instances. The config is a preset, then an optional TOML file,
then ``--set key=value`` overrides with dotted keys (``--set ppo.lr=3e-4 --set env.num_agents=16``);
``separ train --print-config`` shows every key (every :class:`env.types.EnvConfig` field is an
``env.`` key; the old names ``env.agents`` and ``env.episode_steps`` are still accepted).
``--resume`` continues the run in ``--out`` from its last checkpoint with the run's own config
(``--set iterations=N`` may extend it, never shorten it); a run killed before its first
checkpoint restarts from iteration 0 with its metrics emptied.

Files (see :mod:`separ_jax.driver`): ``--out`` must be missing, empty, or a separ run directory
(marked by its ``.separ-run`` file); any other non-empty directory, a file, or a place that
cannot be written is refused before anything is written. A fresh run into an existing run
directory is refused (pass ``--resume`` to continue it or ``--force`` to start it over).
``--force`` starts a separ run directory over: it deletes only the run's own files
(config.toml, metrics.jsonl, checkpoint.msgpack, eval.json), never another file, and is refused
on a directory that is not a separ run.

Several hosts (:mod:`separ_jax.multihost`): ``--coordinator HOST:PORT --num-processes P
--process-id I`` (all three or none) starts process I of P, one per host, all with the same
other arguments; process 0 serves the coordination service at HOST:PORT (an address every host
reaches) and is the only one that reads or writes ``--out`` (and prints the summary). The
environment batch is split over every device of every process (config ``devices = 1``, the
default, is read as 0; ``num_envs`` must divide by the global device count). On resume the run's
config comes from process 0's ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from separ_jax.commands.env_args import LazyChoices


def _preset_names():
    from separ_jax.config import PRESETS

    return tuple(PRESETS)


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a policy (the default command: a CPU demo)",
                              description=__doc__.split("\n\n")[0])
    preset = p.add_argument("--preset", default="demo", help="one of %(presets)s (default: %(default)s)")
    # Read when the help is formatted: separ_jax.config imports env.types and so jax (about 2 s),
    # which `separ --help` and argument errors should not wait for.
    preset.presets = LazyChoices(_preset_names)
    p.add_argument("--config", metavar="FILE.toml", help="TOML file applied over the preset")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], help="override one config key (repeatable)")
    p.add_argument("--out", metavar="DIR", help="run directory (default: runs/<preset>-<time>)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--force", action="store_true",
                   help="start the separ run in --out over: deletes only its own files (config.toml, metrics.jsonl, "
                        "checkpoint.msgpack, eval.json); refused on a directory that is not a separ run")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")
    hosts = p.add_argument_group("several hosts (all three or none; one process per host, same other arguments)")
    hosts.add_argument("--coordinator", metavar="HOST:PORT",
                       help="address of process 0, which serves the coordination service there")
    hosts.add_argument("--num-processes", type=int, metavar="P", help="processes (hosts) in the run")
    hosts.add_argument("--process-id", type=int, metavar="I",
                       help="this process: 0..P-1 (0 writes the run directory)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from env.errors import InputError
    from separ_jax import multihost
    from separ_jax.config import flatten, from_dict, resolve_config, to_toml

    hosts = multihost.check_flags(args.coordinator, args.num_processes, args.process_id)
    if args.resume and args.force:
        raise InputError("--resume and --force exclude each other (--resume continues the run, --force starts it over)")
    if args.force and not args.out:
        raise InputError("--force needs --out DIR (the run to start over)")
    if args.resume and not args.out:
        raise InputError("--resume needs --out DIR (the run to continue)")
    if hosts and not args.print_config:
        # Before anything touches a device. From here on a refusal on one process stops them all.
        multihost.initialize(args.coordinator, args.num_processes, args.process_id)
    if args.resume and hosts and not args.print_config:
        # Process 0 holds the run directory: the others take its run's config.
        config = from_dict(multihost.share_json(multihost.on_writer(lambda: flatten(_resume_config(args)))))
    elif args.resume:
        config = _resume_config(args)
    else:
        config = multihost.everywhere(lambda: resolve_config(args.preset, args.config, args.set))
    if args.print_config:
        sys.stdout.write(to_toml(config))
        return 0
    if hosts:
        config = multihost.everywhere(lambda: dataclasses.replace(config, devices=multihost.data_parallel_devices(config.devices)))
    return _train(args, config, writer=multihost.is_writer())


def _resume_config(args: argparse.Namespace):
    """The config of the run in ``--out``: its config.toml with ``--set`` applied (InputError
    if ``--out`` is not a run directory)."""
    from env.errors import InputError
    from separ_jax.config import apply_overrides, from_dict, load_toml, parse_set

    if not args.print_config:
        # The directory first: a user's directory that merely holds a config.toml is not read
        # as a run's. (--print-config only reads, and shows what a resume would use.)
        from separ_jax.driver import inspect_run_dir

        if not inspect_run_dir(args.out).is_run:
            raise InputError(f"{args.out}: --resume but this is not a run directory (no .separ-run marker, no checkpoint)")
    path = os.path.join(args.out, "config.toml")
    if not os.path.isfile(path):
        raise InputError(f"{args.out}: no config.toml: not a run directory (or it was killed before writing one: "
                         f"start it over with --force)")
    config = from_dict(load_toml(path))
    if args.set:
        config = apply_overrides(config, parse_set(args.set))
    return config


def _train(args: argparse.Namespace, config, writer: bool = True) -> int:
    """Trains ``config`` into ``--out`` and evaluates the result. ``writer``: this process writes
    the run directory and prints (false on processes 1.. of a multi-host run, which only train)."""
    out = args.out or os.path.join("runs", f"{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")

    from separ_jax.driver import NonFiniteLoss, run_training

    def banner():  # printed once every check has passed: a refusal stays one line on stderr
        if not writer:
            print(f"separ train: process {args.process_id} of {args.num_processes}: training with process 0, "
                  f"which writes the run directory (this process writes nothing)", file=sys.stderr)
            return
        print(f"separ train: {config.iterations} iterations of {config.num_envs} envs x {config.rollout_steps} steps, "
              f"{config.env.num_agents} agents on {config.env.map} ({config.env.task}), model {config.model.preset} -> {out}",
              file=sys.stderr)

    quiet = None if writer else open(os.devnull, "w")  # processes 1..: no log, no progress bar
    try:
        result = run_training(config, out, resume=args.resume, force=args.force,
                              log=(lambda m: print(m, file=sys.stderr)) if writer else (lambda m: None),
                              progress_stream=quiet, on_start=banner)
    except NonFiniteLoss as e:
        print(f"separ: error: {e}", file=sys.stderr)
        return 1
    finally:
        if quiet is not None:
            quiet.close()
    summary = {"out": out, "iterations": result.iterations, "seconds": round(result.seconds, 1),
               "throughput": result.last_metrics.get("throughput"),
               "expert_agreement": result.last_metrics.get("expert_agreement")}
    if config.eval_episodes > 0:
        import jax

        from separ_jax import multihost
        from separ_jax.evaluate import Instances, compare_with_expert

        params = result.runner.params
        if multihost.active():
            # Host copies of the replicated parameters: the evaluation runs on this process's own
            # device. Every process evaluates alike, so all of them end (and shut down) together.
            params = jax.device_get(params)
        report = compare_with_expert(config, params, Instances(episodes=config.eval_episodes, seed=config.seed + 1),
                                     sampled=False)
        if not writer:
            return 0
        from separ_jax.checkpoint import atomic_write_text

        atomic_write_text(os.path.join(out, "eval.json"), json.dumps(report, indent=2, sort_keys=True) + "\n")
        g, e = report["greedy"], report["expert"]
        summary["greedy_throughput"] = g["throughput"]
        summary["expert_throughput"] = e["throughput"]
        summary["fraction_of_expert"] = report["fraction_of_expert"]
        print(f"greedy policy: {g['throughput']:.3f} goals/step, {g['deliveries_per_step']:.3f} deliveries/step, "
              f"{g['collisions']:.1f} collisions; expert (PIBT): {e['throughput']:.3f} goals/step -> "
              f"{100 * report['fraction_of_expert']:.0f}% of the expert", file=sys.stderr)
    if writer:
        print(json.dumps(summary))
    return 0
