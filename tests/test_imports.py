"""No import cycles among the project's packages (``env``, ``experts``, ``separ_jax``).

The graph is built statically with :mod:`ast` from every module's source, so it sees imports
inside functions too (a lazy import only hides a cycle until the function runs). Edges:

* ``import a.b.c`` and ``from a.b.c import X`` -> ``a.b.c``;
* ``from a.b import c`` -> ``a.b.c`` when ``c`` is a module, else ``a.b`` (the package's
  ``__init__``); relative imports are resolved against the importing module.

A module's parent packages are not counted as imported: a package ``__init__`` that
re-exports its submodules is the usual layout, not a cycle. Imports under
``if TYPE_CHECKING:`` never run and are skipped.
"""

from __future__ import annotations

import ast
import pathlib

REPO = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("env", "experts", "separ_jax")


def _modules() -> dict[str, pathlib.Path]:
    """``{dotted module name: file}`` for every ``.py`` file of the project's packages."""
    out = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST):
    """Every ``Import``/``ImportFrom`` node, at any depth, outside ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        children = list(ast.iter_child_nodes(node))
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            children = list(node.orelse)
        stack.extend(children)


def import_graph() -> dict[str, set[str]]:
    """``{module: {project modules it imports}}`` (module-level and function-level imports)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in _import_nodes(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                if node.level:
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                targets = []
                for alias in node.names:
                    sub = f"{prefix}.{alias.name}"
                    targets.append(sub if sub in modules else prefix)
            for target in targets:
                # `import a.b.c` names a.b.c; keep the longest prefix that is a project module.
                parts = target.split(".")
                while parts and ".".join(parts) not in modules:
                    parts.pop()
                if parts and ".".join(parts) != name:
                    graph[name].add(".".join(parts))
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[m0, m1, ..., m0]``, or ``None`` (iterative DFS, three colours)."""
    white, grey, black = 0, 1, 2
    colour = dict.fromkeys(graph, white)
    for root in sorted(graph):
        if colour[root] != white:
            continue
        path = [root]
        iters = [iter(sorted(graph[root]))]
        colour[root] = grey
        while iters:
            nxt = next(iters[-1], None)
            if nxt is None:
                colour[path.pop()] = black
                iters.pop()
            elif colour[nxt] == grey:
                return path[path.index(nxt):] + [nxt]
            elif colour[nxt] == white:
                colour[nxt] = grey
                path.append(nxt)
                iters.append(iter(sorted(graph[nxt])))
    return None


def test_graph_sees_the_packages():
    graph = import_graph()
    assert "env.environment" in graph and "experts.pibt" in graph and "separ_jax.train" in graph
    assert "env.types" in graph["env.environment"]


def test_find_cycle_reports_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_env_and_experts_never_import_separ_jax():
    """SPEC §2: ``env`` and ``experts`` never import ``separ_jax``; ``env`` never imports ``experts``."""
    graph = import_graph()
    bad = [
        f"{m} -> {t}"
        for m, targets in graph.items()
        for t in targets
        if (m.split(".")[0] in ("env", "experts") and t.split(".")[0] == "separ_jax")
        or (m.split(".")[0] == "env" and t.split(".")[0] == "experts")
    ]
    assert not bad, bad
