"""Import circles and floors of the `jaxsparse` package, read from the source (no module is imported).

    python tools/import_graph.py          # prints {"modules", "edges", "cycles", "floor_violations"} as JSON

Every `import` / `from ... import` of a `jaxsparse` module counts, at module level or inside a function
(a lazy import that dodges a circle at import time is still a circle of the design); imports under
`if TYPE_CHECKING:` (annotations only, never run) are listed apart (`type_only_cycles`). `from pkg import name`
is an edge to `pkg.name` when that is a module, else to `pkg`; the implicit import of a parent package's
`__init__` is not counted (the top-level `jaxsparse/__init__.py` imports the public API, so every module would
reach every other through it). `jaxsparse.kernels` and `jaxsparse.convert` are read from `kernels/` and
`convert/` (pyproject's package-dir).

Floors: a module of the forward (`FORWARD`) must not import a driver (`DRIVERS`): the command lines,
benchmarks, evaluation, `api` and what only drivers use.
"""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"jaxsparse": ROOT / "jaxsparse", "jaxsparse.kernels": ROOT / "kernels",
                "jaxsparse.convert": ROOT / "convert"}
# what the compiled forward is made of (and may import)
FORWARD = ("jaxsparse.kernels", "jaxsparse.attention", "jaxsparse.parallel", "jaxsparse.sharding",
           "jaxsparse.layers", "jaxsparse.geometry", "jaxsparse.precision", "jaxsparse.models",
           "jaxsparse.analysis.capture", "jaxsparse.analysis.mass", "jaxsparse.analysis.recall",
           "jaxsparse.analysis.statistics", "jaxsparse.analysis.skips")
# what drives the forward: never imported by it
DRIVERS = ("jaxsparse.api", "jaxsparse.cli", "jaxsparse.model_options", "jaxsparse.analysis.report",
           "jaxsparse.analysis.cli", "jaxsparse.analysis.plots", "jaxsparse.benchmarks", "jaxsparse.eval",
           "jaxsparse.projections.cli", "jaxsparse.projections.train", "jaxsparse.projections.evaluate")


def modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the package."""
    found = {}
    for prefix, folder in PACKAGE_DIRS.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[0] in ("kernels", "convert") and prefix == "jaxsparse":
                continue  # not a folder of the jaxsparse/ tree
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([prefix, *parts])] = path
    return found


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _type_checking(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (getattr(test, "id", None) == "TYPE_CHECKING"
                                         or getattr(test, "attr", None) == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST, type_only: bool):
    """The import statements of `tree`: those that run (`type_only` False) or those under TYPE_CHECKING."""
    pending = [(tree, False)]
    while pending:
        node, guarded = pending.pop()
        if isinstance(node, ast.Import | ast.ImportFrom) and guarded == type_only:
            yield node
        for child in ast.iter_child_nodes(node):
            pending.append((child, guarded or _type_checking(node)))


def imports(name: str, path: Path, known: dict[str, Path], type_only: bool = False) -> set[str]:
    """The package modules `name` imports (anywhere in its source; with `type_only`, under TYPE_CHECKING)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    targets = set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path)), type_only):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                targets.add(full if full in known else base)
    return {t for t in targets if t in known and t != name}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def report() -> dict:
    known = modules()
    graph = {name: imports(name, path, known) for name, path in known.items()}
    violations = sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets
                        if _within(a, FORWARD) and _within(b, DRIVERS))
    typed = {name: graph[name] | imports(name, path, known, type_only=True) for name, path in known.items()}
    return {"modules": len(graph), "edges": sum(len(t) for t in graph.values()), "cycles": cycles(graph),
            "type_only_cycles": [c for c in cycles(typed) if c not in cycles(graph)],
            "floor_violations": violations}


if __name__ == "__main__":
    print(json.dumps(report(), indent=1))
