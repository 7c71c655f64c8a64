"""Imports run one way: a module of posepipe imports only its own layer or the layers below.

The order is declared once, here (lowest first; layers on one line are peers, which may not
import each other). ``posepipe.testing`` may import anything; nothing in the product imports it.
Every ``import`` and ``from ... import`` is read with ``ast``, function-level (lazy) ones included.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

from helpers.paths import ROOT


def package_folders(root: Path = ROOT) -> dict[str, Path]:
    """Each top package of the distribution and its folder, as pyproject.toml's ``package-dir`` maps
    them (``""`` is the folder the packages are found in)."""
    mapping = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    found = {"posepipe": root / mapping[""] / "posepipe"}
    return found | {package: root / folder for package, folder in mapping.items() if package}


PACKAGES = package_folders()

# lowest first; a tuple is one layer of peers
LAYERS: list[tuple[str, ...]] = [
    ("posepipe", "posepipe.data", "posepipe.manifests"),  # the package root (__version__), data files
    ("posepipe.core",),
    ("posepipe.io", "posepipe.geometry"),
    ("posepipe.pascal3d",),
    ("posepipe.objectnet3d",),  # ObjectNet3D's layout and records (reads them with pascal3d's parsers)
    ("posepipe.shapenet",),  # ShapeNetCore's layouts and files (reads pascal3d's synset list)
    ("posepipe.synth", "posepipe.jitter", "posepipe.dictionary"),
    # the prepared files as torch Datasets + the balanced batches: the public API and train's loader
    ("posepipe.datasets",),
    ("posepipe.models",),
    ("posepipe.training",),
    ("posepipe.evaluation",),
    ("posepipe.report",),
    ("posepipe.stages",),
    ("posepipe.cli",),
]
TESTING = "posepipe.testing"
RANK = {unit: i for i, layer in enumerate(LAYERS) for unit in layer}


def unit_of(module: str) -> str | None:
    """The layer unit of a dotted module name: its longest declared prefix."""
    if module == TESTING or module.startswith(TESTING + "."):
        return TESTING
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in RANK:
            return prefix
    return None


def modules(packages: dict[str, Path]) -> list[tuple[str, Path]]:
    out = []
    for package, folder in packages.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out.append((".".join([package, *parts]), path))
    return out


def imports_of(module: str, path: Path) -> list[tuple[int, str]]:
    """``(line, imported module)`` of every posepipe import in a file (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")
                parts = parts if is_package else parts[:-1]
                parts = parts[: len(parts) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            # ``from posepipe import cli`` imports the subpackage posepipe.cli: judge that, not the root
            found += [(node.lineno, f"{base}.{a.name}" if base == "posepipe" and f"posepipe.{a.name}" in RANK
                       else base) for a in node.names]
    return [(line, name) for line, name in found if name == "posepipe" or name.startswith("posepipe.")]


def violations(packages: dict[str, Path] = PACKAGES, root: Path = ROOT) -> list[str]:
    bad = []
    for module, path in modules(packages):
        own = unit_of(module)
        assert own is not None, f"{module} is in no declared layer: add it to LAYERS"
        for line, target in imports_of(module, path):
            dest = unit_of(target)
            where = f"{path.relative_to(root)}:{line}: {module} imports {target}"
            if dest is None:
                bad.append(f"{where} (no declared layer)")
            elif dest == TESTING:
                if own != TESTING:
                    bad.append(f"{where} (the product must not import posepipe.testing)")
            elif own == TESTING or dest == own:
                continue
            elif RANK[dest] >= RANK[own]:
                bad.append(f"{where} ({dest} is not below {own})")
    return bad


def test_every_module_is_in_a_layer_and_imports_run_downwards():
    bad = violations()
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    """A (lazy) import of report from core, a relative import of testing from io and a peer import
    between jitter and synth are caught; imports downwards and within a folder are not."""
    fake = tmp_path / "pipeline" / "posepipe"
    for folder in ("core", "io", "jitter"):
        (fake / folder).mkdir(parents=True)
    (fake / "core" / "up.py").write_text("def f():\n    from posepipe.report import tables\n")
    (fake / "io" / "t.py").write_text("from ..testing import train_fixtures\n")
    (fake / "io" / "ok.py").write_text("from posepipe.core import errors\nfrom . import t\nimport posepipe.core.lock\n")
    (fake / "jitter" / "peer.py").write_text("from posepipe import synth\nfrom posepipe import __version__\n")
    bad = violations({"posepipe": fake}, tmp_path)
    assert len(bad) == 3, bad
    assert any("posepipe.core.up imports posepipe.report" in b for b in bad)
    assert any("posepipe.io.t imports posepipe.testing" in b for b in bad)
    assert any("posepipe.jitter.peer imports posepipe.synth" in b for b in bad)


@pytest.mark.parametrize("module, unit", [("posepipe.core.registry", "posepipe.core"),
                                          ("posepipe.stages.train", "posepipe.stages"),
                                          ("posepipe.testing.jitter_fixture", TESTING),
                                          ("posepipe", "posepipe")])
def test_unit_of(module, unit):
    assert unit_of(module) == unit
