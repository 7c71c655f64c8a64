"""``posepipe prepare renderforcnn``: index and resize Render-for-CNN images into ``rendered.h5``.

Reference (inputs, outputs and every stored field): ``docs/prepare.md``, section
"Reference: `posepipe prepare renderforcnn`".

Convention: degrees for angles; rotations act on column vectors (object to camera).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.io import contracts as C
from posepipe.io.h5 import stored_root
from posepipe.pascal3d.layout import CLASSES, RENDERFORCNN_DIR, SYNSETS
from posepipe.pascal3d.renderforcnn import index_tree, resize_one, sample, write_rendered

SHOWN_BAD_NAMES = 20  # badly named files listed one a line; the rest are counted


def image_tree(manifest: dict, workdir: Path) -> Path:
    """The ``syn_images_cropped_bkg_overlaid`` folder: under ``root`` (default
    ``WORKDIR/data/renderforcnn``), or ``root`` itself when it is that folder."""
    root = (Path(manifest["root"]) if manifest["root"] else Path(workdir) / "data" / "renderforcnn").absolute()
    if root.name != RENDERFORCNN_DIR and not (root / RENDERFORCNN_DIR).is_dir() and \
            any((root / s).is_dir() for s in SYNSETS.values()):
        return root
    return root if root.name == RENDERFORCNN_DIR else root / RENDERFORCNN_DIR


def _inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    return {"images": image_tree(manifest, workdir)}


def _log_bad_names(bad: list[tuple[str, str]], tree: Path, log) -> None:
    for rel, why in bad[:SHOWN_BAD_NAMES]:
        log(f"warning: skipped {tree / rel}: {why}")
    if len(bad) > SHOWN_BAD_NAMES:
        log(f"warning: ... and {len(bad) - SHOWN_BAD_NAMES} more badly named files")


def _summary(kept, found: dict[str, list], classes: list[str], size: int, bad: list, unreadable: int) -> str:
    counts = Counter(e.cls for e in kept)
    available = {c: len(v) for c, v in found.items()}
    lines = [f"{len(kept)} rendered images, {size} x {size}", ""]
    lines += text_table(["class", "found", "kept"], [[c, available[c], counts[c]] for c in classes if available[c]],
                        min_widths=[max(len(c) for c in classes), 8, 8])
    if bad or unreadable:
        lines += ["", "left out:"]
        if bad:
            lines.append(f"  {len(bad):6d}  badly named files")
        if unreadable:
            lines.append(f"  {unreadable:6d}  unreadable images")
    return "\n".join(lines)


def run(manifest: dict, inputs) -> dict:
    tree = inputs.paths["images"]
    classes = [c for c in CLASSES if c in (manifest["classes"] or CLASSES)]
    size = int(manifest["size"])
    found, bad = index_tree(tree, classes)
    _log_bad_names(bad, tree, inputs.log)
    entries = sample(found, int(manifest["per_class"]), int(manifest["seed"]))
    if not entries:
        raise InputError("no Render-for-CNN images ({synset}/{md5}/{synset}_{md5}_a.._e.._t.._d...png)", path=tree,
                         hint="check --root; `posepipe synth renderforcnn` writes a synthetic tree")
    level = int(manifest["compression"])
    items = [(str(tree / e.path), size, level) for e in entries]
    unreadable = []

    def skip(k: int, error: str) -> None:
        if manifest["strict"]:
            raise InputError(error.split(": ", 1)[-1], path=items[k][0])
        inputs.log(f"warning: skipped {error}")
        unreadable.append(k)

    kept = write_rendered(inputs.output, entries, inputs.runner.map(resize_one, items, desc="resizing", unit="image"),
                          size, level, stored_root(tree, inputs.workdir), skip)
    if not kept:
        raise InputError("no readable Render-for-CNN image", path=tree)
    return {"summary": _summary(kept, found, classes, size, bad, len(unreadable)),
            "attrs": {"images": len(kept), "bad_names": len(bad)}}


STAGE = Stage(
    name="prepare-renderforcnn",
    version=1,
    run=run,
    output=C.RENDERED,
    inputs=_inputs,
    dataset_root=image_tree,
    upstream=("synth-renderforcnn",),
    options=(
        Option(("--root",), "root", "Folder holding syn_images_cropped_bkg_overlaid (or that folder itself; "
               "default WORKDIR/data/renderforcnn, where `posepipe synth renderforcnn` writes).", metavar="DIR"),
        Option(("--per-class",), "per_class", "Seeded sample of N images per class (0: all).", metavar="N"),
        Option(("--size",), "size", "Side of the stored images in pixels (default 224).", metavar="PIXELS"),
        Option(("--seed",), "seed", "Seed of the --per-class sample.", metavar="INT"),
        Option(("--strict",), "strict", "Stop at the first unreadable image (exit status 2).", is_flag=True),
    ),
    checks={
        "per_class": Check(min=0),
        "size": Check(min=8, max=4096),
        "compression": Check(min=0, max=9),
        "classes": Check(types=(list,), choices=CLASSES),
    },
    examples="""
posepipe prepare renderforcnn                  # WORKDIR/data/renderforcnn
posepipe prepare renderforcnn --root ~/RenderForCNN/data --per-class 20000
""",
)
