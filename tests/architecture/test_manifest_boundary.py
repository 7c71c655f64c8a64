"""The raw manifest stops at the stage boundary: no module below the stages indexes one.

A stage (``posepipe.stages``) reads its manifest and builds typed settings (e.g.
:class:`posepipe.training.config.TrainConfig`) that it hands to the layers below. Every module
of the package except the manifest machinery (``posepipe.core``) and the command line
(``posepipe.cli``) is read with ``ast``: a name that says it is a manifest (``manifest``,
``train_manifest``, ...) may not be subscripted (``manifest["optim"]``) nor read with ``.get`` /
``.setdefault`` / ``.pop``, except in a ``from_manifest`` method (where a config is built).
"""

from __future__ import annotations

import ast
from pathlib import Path

import posepipe

PACKAGE = Path(posepipe.__file__).resolve().parent
EXEMPT = ("core", "cli")  # the manifest machinery, and the command line above the stages
READS = ("get", "setdefault", "pop")
BUILDERS = ("from_manifest",)


def is_manifest(node: ast.AST) -> bool:
    return isinstance(node, ast.Name) and "manifest" in node.id.lower()


def manifest_reads(source: str, filename: str = "<module>") -> list[tuple[int, str]]:
    """``(line, code)`` of every read of a manifest's keys outside a ``from_manifest`` method."""
    found = []

    def visit(node: ast.AST, builder: bool) -> None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            builder = builder or node.name in BUILDERS
        if not builder:
            if isinstance(node, ast.Subscript) and is_manifest(node.value):
                found.append((node.lineno, ast.unparse(node)))
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                  and node.func.attr in READS and is_manifest(node.func.value)):
                found.append((node.lineno, ast.unparse(node)))
        for child in ast.iter_child_nodes(node):
            visit(child, builder)

    visit(ast.parse(source, filename=filename), False)
    return found


def modules_below_the_stages() -> list[Path]:
    return [p for p in sorted(PACKAGE.rglob("*.py")) if p.relative_to(PACKAGE).parts[0] not in EXEMPT]


def test_no_module_below_the_stages_reads_a_manifests_keys():
    offences = [f"{path.relative_to(PACKAGE.parent)}:{line}: {code}" for path in modules_below_the_stages()
                for line, code in manifest_reads(path.read_text(), str(path))]
    assert not offences, "read the stage's config instead:\n" + "\n".join(offences)


def test_the_scan_covers_the_inner_layers():
    scanned = {p.relative_to(PACKAGE).parts[0] for p in modules_below_the_stages()}
    assert {"training", "models", "evaluation", "report", "datasets", "io"} <= scanned
    assert not scanned & set(EXEMPT)


def test_the_scan_finds_every_kind_of_read_and_allows_the_config_builder():
    source = '''
def loop(manifest, config):
    lr = manifest["optim"]["lr"]
    decay = manifest.get("lr_decay", 0.1)
    other = train_manifest["seed"]
    return config.optim.lr


class Config:
    @classmethod
    def from_manifest(cls, manifest):
        return cls(manifest["model"], manifest.get("repr"))
'''
    found = manifest_reads(source)
    assert found == [(3, "manifest['optim']"), (4, "manifest.get('lr_decay', 0.1)"), (5, "train_manifest['seed']")]
