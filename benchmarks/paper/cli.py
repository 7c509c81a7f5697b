"""The command line of :mod:`benchmarks.paper`: parse, run one experiment, write its three files.

Every bad input (argparse's own errors and :class:`env.errors.InputError`) is one line
``paper: error: ...`` on stderr with exit status 2, never a traceback; progress goes to stderr;
stdout gets the Markdown (or, with ``--json``, the JSON object).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional

from . import EXPERIMENTS

PROG = "python -m benchmarks.paper"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, as every other bad input
        self.exit(2, f"paper: error: {message}\n")


def experiment_module(name: str):
    """The module of experiment ``name`` (``add_arguments``, ``execute``, ``markdown``, ``plot``)."""
    from benchmarks.paper import lmapf, ood, pogema, runtime, throughput

    return {"throughput": throughput, "runtime": runtime, "ood": ood, "pogema": pogema, "lmapf": lmapf}[name]


def build_parser() -> argparse.ArgumentParser:
    """The parser: one sub-command per experiment, each with the common flags."""
    from .common import DEFAULT_OUT

    parser = _Parser(prog=PROG, description="Run one of the paper's experiments: JSON, PNG and a Markdown table.")
    sub = parser.add_subparsers(dest="experiment", metavar="NAME", parser_class=_Parser, required=True)
    for name in EXPERIMENTS:
        module = experiment_module(name)
        p = sub.add_parser(name, help=(module.__doc__ or "").split("\n\n")[0].replace("\n", " "),
                           description=module.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
        p.add_argument("--quick", action="store_true", help="about a CPU minute: few agent counts, steps and maps")
        p.add_argument("--json", action="store_true", help="also print the JSON object on stdout")
        p.add_argument("--out", default=str(DEFAULT_OUT), metavar="DIR",
                       help="where NAME.json, NAME.png and NAME.md go (default benchmarks/paper/)")
        p.add_argument("--seed", type=int, default=0, metavar="S", help="PRNG seed of the instances (default 0)")
        module.add_arguments(p)
    return parser


def main(argv: Optional[list[str]] = None) -> int:
    """Runs ``python -m benchmarks.paper ARGV``; returns the exit status (0, or 2 on bad input)."""
    from env.errors import InputError

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, already one line)
        return int(e.code or 0)
    name = args.experiment
    module = experiment_module(name)
    log = lambda *parts: print(f"paper {name}:", *parts, file=sys.stderr, flush=True)
    try:
        from .common import check_out_dir

        out = check_out_dir(args.out)
        t0 = time.perf_counter()
        result = module.execute(args, log)
        result["wall_s"] = time.perf_counter() - t0
    except InputError as e:
        print(f"paper: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("paper: interrupted", file=sys.stderr)
        return 130
    files = write_outputs(name, module, result, out, argv, args.quick, log)
    text = files.pop("_json_text")
    print(text if args.json else files.pop("_markdown"))
    log(f"wrote {', '.join(str(p) for k, p in files.items() if k in ('json', 'md', 'png') and p)} "
        f"in {result['wall_s']:.0f} s")
    return 0


def write_outputs(name: str, module, result: dict, out, argv: list[str], quick: bool, log=lambda *_: None) -> dict:
    """Writes ``NAME.png`` (if matplotlib is there), ``NAME.md`` and ``NAME.json`` into ``out``.

    Adds ``command``, ``quick``, ``machine`` and ``files`` (``json``, ``md``, ``png``: the file
    names in ``out``; ``png`` None with ``png_missing`` the reason) to ``result``. Returns the
    files' paths (same keys) plus the JSON text and the Markdown (``_json_text``, ``_markdown``).
    """
    from . import plotting
    from .common import machine, to_json, write_text

    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{name}.json", "md": out / f"{name}.md", "png": out / f"{name}.png"}
    result.update(command=f"{PROG} {' '.join(argv)}", quick=quick, machine=machine())
    reason = module.plot(result, str(paths["png"]))
    if reason:
        log(f"{paths['png'].name} not written: {reason}")
    files = {"json": str(paths["json"]), "md": str(paths["md"]), "png": None if reason else str(paths["png"])}
    if reason:
        files["png_missing"] = reason
    # The JSON names its sibling files, not this machine's absolute paths.
    result["files"] = {k: (v if k == "png_missing" or v is None else paths[k].name) for k, v in files.items()}
    markdown = module.markdown(result) + f"\nCommand: `{result['command']}`; wall {result.get('wall_s', 0):.0f} s.\n"
    write_text(paths["md"], markdown)
    text = to_json(result)
    write_text(paths["json"], text + "\n")
    return dict(files, _json_text=text, _markdown=markdown)
