"""The layers of docs/ARCHITECTURE.md, checked on the code: every import of app/ and workers/
(module level, inside functions, under TYPE_CHECKING) points down or stays inside its layer, no
layer imports what it is forbidden, and no modules import each other in a circle
(`tests.support.imports` walks the tree). The contract is the data below, in terms of package
prefixes, so that moving a module inside its package changes nothing here; a new top-level
package must be given its layer (a module in no layer fails the test)."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import pytest

from tests.support import REPO_ROOT
from tests.support.imports import Violation, check_layers, import_graph

#: The packages walked.
PACKAGES = ("app", "workers")

#: The layers, highest first: a module may import its own layer and the layers below it. A
#: module belongs to the layer of its longest matching prefix (``app.core.config`` is in
#: "settings", ``app.core.files`` in "core helpers"). Prefixes that match no module (a package
#: another branch adds or removes) are harmless.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("command line", ("app.cli", "app.cli_ingest")),
    # The app factory and the server that serves it (timeouts, connection limit).
    ("app factory", ("app.main", "app.server")),
    ("HTTP API", ("app.api",)),
    ("worker", ("workers",)),
    ("evaluation", ("app.eval",)),
    ("HTTP client", ("app.client",)),
    ("services", ("app.services",)),
    ("index", ("app.index",)),
    ("job queue", ("app.jobs",)),
    ("storage", ("app.storage",)),
    ("API schemas", ("app.schemas",)),
    ("database", ("app.core.db", "app.models")),
    # Settings read the defaults of the vision options from their dataclasses.
    ("settings", ("app.core.config", "app.core.config_docs")),
    # Above the vision core, so that the vision core imports nothing of app.core.
    ("core helpers", ("app.core",)),
    ("vision core", ("app.vision",)),
    # Below both app.core and app.vision (issue 20: geo.py's new place).
    ("common", ("app.common",)),
    ("exceptions", ("app.exceptions",)),
    ("package", ("=app",)),  # app/__init__.py (the version) alone, not the modules below it
)

_NOT_PURE = ("fastapi", "starlette", "uvicorn", "sqlalchemy", "alembic", "faiss", "pymilvus",
             "milvus_lite", "httpx", "prometheus_client", "pydantic_settings")

#: Layer -> what it may not import although it stands higher (module prefixes, of the tree or
#: outside it).
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "vision core": _NOT_PURE,  # pure: arrays in, arrays out
    "common": _NOT_PURE,
    # Of app.core, only the settings read the vision core.
    "core helpers": ("app.vision",),
    "database": ("app.vision",),
    "services": ("fastapi", "starlette"),  # no HTTP in the services
    "index": ("fastapi", "starlette"),
}

#: What the tree did against the contract when the check came (issue 20); every entry was
#: removed by issue 20's moves (geo.py below app.core and app.vision, the circles cut,
#: whitening's file I/O out of the vision core), so none is left. An entry added here must
#: name the issue that removes it (a stale entry is reported as a warning).
#: (kind, importer prefix, imported prefix; for a cycle its modules, sorted).
KNOWN_VIOLATIONS_REMOVED_BY_ISSUE_20_MOVES: tuple[tuple[str, str, str], ...] = ()


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _known(violation: Violation, entry: tuple[str, str, str]) -> bool:
    kind, importer, imported = entry
    if violation.kind != kind or not _under(violation.importer, importer):
        return False
    return violation.imported == imported if kind == "cycle" else _under(violation.imported, imported)


def contract_violations(root: Path) -> list[Violation]:
    return check_layers(import_graph(root, PACKAGES), LAYERS, FORBIDDEN)


def test_app_and_workers_keep_the_layers_of_the_architecture():
    violations = contract_violations(REPO_ROOT)
    new = [v for v in violations
           if not any(_known(v, entry) for entry in KNOWN_VIOLATIONS_REMOVED_BY_ISSUE_20_MOVES)]
    assert not new, "the layer contract (tests/test_architecture.py) is broken:\n" + "\n".join(
        map(str, new))
    stale = [entry for entry in KNOWN_VIOLATIONS_REMOVED_BY_ISSUE_20_MOVES
             if not any(_known(v, entry) for v in violations)]
    for entry in stale:
        warnings.warn(f"KNOWN_VIOLATIONS_REMOVED_BY_ISSUE_20_MOVES: {entry} no longer occurs: "
                      "delete it", stacklevel=1)


def _planted_tree(tmp_path: Path, files: dict[str, str]) -> Path:
    """A copy of today's app/ and workers/ (the Python files) with ``files`` added."""
    root = tmp_path / "tree"
    for package in PACKAGES:
        shutil.copytree(REPO_ROOT / package, root / package,
                        ignore=shutil.ignore_patterns("__pycache__", "static"))
    for relative, text in files.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(text)
    return root


@pytest.mark.parametrize("planted, kind, importer, imported", [
    # The vision core reaching up into the index, at module level.
    ({"app/vision/planted.py": "import app.index\n"}, "upward", "app.vision.planted", "app.index"),
    # ... and into the services from inside a function, by a relative import.
    ({"app/vision/planted.py": "def f():\n    from ..services import model\n"},
     "upward", "app.vision.planted", "app.services.model"),
    # The index importing the HTTP API under TYPE_CHECKING.
    ({"app/index/planted.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                              "    from app.api.deps import IndexDep\n"},
     "upward", "app.index.planted", "app.api.deps"),
    # A web framework in the vision core, a vision import in a core helper.
    ({"app/vision/planted.py": "def f():\n    import fastapi.responses\n"},
     "forbidden", "app.vision.planted", "fastapi"),
    ({"app/core/planted.py": "from app.vision import windows\n"},
     "forbidden", "app.core.planted", "app.vision.windows"),
    # Two service modules importing each other (one of them lazily).
    ({"app/services/planted_a.py": "from app.services import planted_b\n",
      "app/services/planted_b.py": "def f():\n    from app.services.planted_a import g\n"},
     "cycle", "app.services.planted_a", "app.services.planted_a, app.services.planted_b"),
    # A new package nobody gave a layer.
    ({"app/newpkg/__init__.py": "", "app/newpkg/mod.py": "import numpy\n"},
     "no layer", "app.newpkg.mod", ""),
])
def test_the_contract_reports_a_planted_violation(tmp_path, planted, kind, importer, imported):
    found = contract_violations(_planted_tree(tmp_path, planted))
    matches = [v for v in found if (v.kind, v.importer, v.imported) == (kind, importer, imported)]
    assert matches, f"not reported: {kind} {importer} -> {imported}; found:\n" + "\n".join(
        map(str, found))
    # Nothing but the plant is new against today's tree.
    today = {(v.kind, v.importer, v.imported) for v in contract_violations(REPO_ROOT)}
    new = {(v.kind, v.importer, v.imported) for v in found} - today
    assert new <= {(kind, importer, imported), ("no layer", "app.newpkg", "")}, new
