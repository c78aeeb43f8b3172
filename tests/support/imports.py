"""The import graph of a source tree and the checks of a layer contract on it
(`tests/test_architecture.py` holds the contract: the layers and what each may not import).

Every ``import`` and ``from ... import`` statement counts, wherever it stands: module level,
inside a function, under ``if TYPE_CHECKING:`` or in a ``try``. An import names the module it
loads (``from app.core import files`` -> ``app.core.files``; ``from app.core.files import
atomic_write`` -> ``app.core.files``); relative imports are resolved against the importing
module's package. Imports made from strings (``importlib.import_module``) are not seen.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Import:
    importer: str  # dotted module name
    imported: str  # a module of the tree, or the top-level name of an outside package
    line: int
    internal: bool  # imported is a module of the tree


@dataclass(frozen=True)
class Violation:
    kind: str  # "upward", "forbidden", "cycle", "no layer"
    importer: str
    imported: str  # for a cycle: its modules, sorted, ", " joined
    line: int
    detail: str

    def __str__(self) -> str:
        where = f"{self.importer}:{self.line}" if self.line else self.importer
        return f"{self.kind}: {where} -> {self.imported} ({self.detail})"


def module_names(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    """Dotted name -> file of every module below ``root/<package>`` (a package is its
    ``__init__.py``)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _known_prefix(name: str, modules: Mapping[str, Path]) -> str | None:
    """The longest leading part of ``name`` that is a module of the tree."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: Mapping[str, Path],
               internal_roots: Iterable[str]) -> list[Import]:
    """Every import of one module (see the module docstring)."""
    roots = set(internal_roots)
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    names: list[tuple[str, int]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                # `from pkg import name`: the module pkg.name when there is one, else pkg.
                sub = f"{base}.{alias.name}"
                names.append((sub if sub in modules else base, node.lineno))
    out = []
    for name, line in names:
        if name.split(".")[0] in roots:
            target = _known_prefix(name, modules)
            out.append(Import(module, target or name, line, target is not None))
        else:
            out.append(Import(module, name.split(".")[0], line, False))
    return out


def import_graph(root: Path, packages: Sequence[str]) -> list[Import]:
    """Every import of every module below ``root/<package>`` for ``packages``."""
    modules = module_names(root, packages)
    return [imp for module, path in modules.items()
            for imp in imports_of(module, path, modules, packages)]


def layer_of(module: str, layers: Sequence[tuple[str, Sequence[str]]]) -> int | None:
    """Index (0 = highest) of the layer whose prefix matches ``module`` most closely: a prefix
    matches itself and the modules below it (``app.core`` matches ``app.core.db``); one written
    ``=name`` matches the module ``name`` only (a package's ``__init__``, not its modules)."""
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(layers):
        for prefix in prefixes:
            if prefix.startswith("="):
                matches = module == prefix[1:]
            else:
                matches = module == prefix or module.startswith(prefix + ".")
            if matches and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    return best


def cycles(graph: Iterable[Import]) -> list[list[str]]:
    """The import circles among the tree's modules: each strongly connected component of two
    or more modules (or a module importing itself), its members sorted."""
    edges: dict[str, set[str]] = {}
    for imp in graph:
        edges.setdefault(imp.importer, set())
        if imp.internal:
            edges[imp.importer].add(imp.imported)
            edges.setdefault(imp.imported, set())
    # Tarjan's algorithm, iterative (no recursion limit on a deep chain).
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out = []
    counter = 0
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(edges[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1 or node in edges[node]:
                    out.append(sorted(component))
    return sorted(out)


def check_layers(graph: Sequence[Import], layers: Sequence[tuple[str, Sequence[str]]],
                 forbidden: Mapping[str, Sequence[str]]) -> list[Violation]:
    """The contract's violations: a module in no layer; an import of a module of a HIGHER
    layer (imports within one layer are free); an import ``forbidden`` to the importer's layer
    (layer name -> module prefixes, inside or outside the tree); an import circle."""
    out = []
    modules = {imp.importer for imp in graph}
    for module in sorted(modules):
        if layer_of(module, layers) is None:
            out.append(Violation("no layer", module, "", 0, "add its package to the layers"))
    for imp in graph:
        mine = layer_of(imp.importer, layers)
        if mine is None:
            continue
        name = layers[mine][0]
        for prefix in forbidden.get(name, ()):
            if imp.imported == prefix or imp.imported.startswith(prefix + "."):
                out.append(Violation("forbidden", imp.importer, imp.imported, imp.line,
                                     f"layer {name!r} may not import {prefix}"))
        if imp.internal:
            theirs = layer_of(imp.imported, layers)
            if theirs is not None and theirs < mine:
                out.append(Violation("upward", imp.importer, imp.imported, imp.line,
                                     f"{name!r} stands below {layers[theirs][0]!r}"))
    for component in cycles(graph):
        out.append(Violation("cycle", component[0], ", ".join(component), 0,
                             f"an import circle of {len(component)} modules"))
    return out
