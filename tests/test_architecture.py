"""The layering of the library, read from its sources with ``ast``.

Layer order (docs/architecture.md): ``workbench`` <- ``estimation``,
``identification`` <- ``design`` <- ``experiments``. A package imports only from
its own layer and the layers below; no module imports another module's private
(``_``-prefixed) names, and a private module is imported only inside its package.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("workbench", "estimation", "identification", "design", "experiments")
ALLOWED = {
    "workbench": {"workbench"},
    "estimation": {"workbench", "estimation"},
    "identification": {"workbench", "identification"},
    "design": {"workbench", "estimation", "identification", "design"},
    "experiments": set(PACKAGES),
}


def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield pkg, path


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path):
    """``(lineno, module, name or None)`` of every import in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, None
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                yield node.lineno, node.module, a.name


def _violations():
    layer, private = [], []
    for pkg, path in _modules():
        here = _module_name(path)
        where = f"{path.relative_to(ROOT)}"
        for line, mod, name in _imports(path):
            top = mod.split(".")[0]
            if top in PACKAGES and top not in ALLOWED[pkg]:
                layer.append(f"{where}:{line}: {pkg} imports {mod}")
            if top not in PACKAGES:
                continue
            parts = mod.split(".")
            # A private module (pkg._x) only from inside its own package.
            for i, part in enumerate(parts[1:], start=1):
                if part.startswith("_") and not part.startswith("__"):
                    owner = ".".join(parts[:i])
                    if not (here == owner or here.startswith(owner + ".")):
                        private.append(f"{where}:{line}: imports private module {mod}")
            if name is not None and name.startswith("_") and mod != here:
                private.append(f"{where}:{line}: imports private name {name} from {mod}")
    return layer, private


def test_the_walk_sees_every_package():
    files = list(_modules())
    assert ROOT == Path(__file__).resolve().parent.parent
    assert {p for p, _ in files} == set(PACKAGES)
    assert len(files) > 40


def test_no_import_against_the_layer_order():
    layer, _ = _violations()
    assert layer == [], "\n".join(layer)


def test_no_private_imports_across_modules():
    _, private = _violations()
    assert private == [], "\n".join(private)


@pytest.mark.parametrize(
    ("source", "expect"),
    [
        ("from experiments.cli import main\n", "workbench imports experiments.cli"),
        ("from workbench.sensors import _butter\n", "imports private name _butter"),
        ("import estimation._secret\n", "imports private module estimation._secret"),
    ],
)
def test_the_checks_catch_a_violation(tmp_path, monkeypatch, source, expect):
    """The walk itself can fail: a planted bad import in a workbench module is found."""
    pkg = tmp_path / "workbench"
    pkg.mkdir()
    (pkg / "bad.py").write_text(source)
    for other in PACKAGES[1:]:
        (tmp_path / other).mkdir()
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    layer, private = _violations()
    assert any(expect in v for v in layer + private), (layer, private)
