"""``posepipe prepare renderforcnn``: index and resize Render-for-CNN images into ``rendered.h5``.

Reference (inputs, outputs and every stored field): ``docs/prepare.md``, section
"Reference: `posepipe prepare renderforcnn`".

Convention: degrees for angles; rotations act on column vectors (object to camera).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.stage import Check, Option, Stage
from posepipe.core.tables import text_table
from posepipe.io import contracts as C
from posepipe.io.h5 import stored_root
from posepipe.io.handover import handover_for
from posepipe.io.image_stacks import CODECS
from posepipe.objectnet3d.layout import render_class_number, synset_table
from posepipe.pascal3d.layout import RENDERFORCNN_DIR
from posepipe.pascal3d.renderforcnn import (
    RenderedWriter,
    TreeIndex,
    index_tree,
    plan_batches,
    resize_batch,
    write_rendered,
)

SHOWN_BAD_NAMES = 20  # badly named files listed one a line; the rest are counted


def image_tree(manifest: dict, workdir: Path) -> Path:
    """The ``syn_images_cropped_bkg_overlaid`` folder: under ``root`` (default
    ``WORKDIR/data/renderforcnn``), or ``root`` itself when it is that folder."""
    root = (Path(manifest["root"]) if manifest["root"] else Path(workdir) / "data" / "renderforcnn").absolute()
    if root.name != RENDERFORCNN_DIR and not (root / RENDERFORCNN_DIR).is_dir() and \
            any((root / s).is_dir() for s in synset_table().values()):
        return root
    return root if root.name == RENDERFORCNN_DIR else root / RENDERFORCNN_DIR


def _inputs(manifest: dict, workdir: Path) -> dict[str, Path]:
    return {"images": image_tree(manifest, workdir)}


def _log_bad_names(index: TreeIndex, log) -> None:
    for rel, why in index.bad[:SHOWN_BAD_NAMES]:
        log(f"warning: skipped {index.tree / rel}: {why}")
    if index.bad_count > SHOWN_BAD_NAMES:
        log(f"warning: ... and {index.bad_count - SHOWN_BAD_NAMES} more badly named files")


def _summary(written: dict[str, int], index: TreeIndex, classes: list[str], size: int, unreadable: int) -> str:
    lines = [f"{sum(written.values())} rendered images, {size} x {size}", ""]
    lines += text_table(["class", "found", "kept"], [[c, index.count(c), written.get(c, 0)] for c in classes
                                                     if index.count(c)],
                        min_widths=[max(len(c) for c in classes), 8, 8])
    if index.bad_count or unreadable:
        lines += ["", "left out:"]
        if index.bad_count:
            lines.append(f"  {index.bad_count:6d}  badly named files")
        if unreadable:
            lines.append(f"  {unreadable:6d}  unreadable images")
    return "\n".join(lines)


def run(manifest: dict, inputs) -> dict:
    tree = inputs.paths["images"]
    table = synset_table()  # Pascal3D+'s 12, then ObjectNet3D's classes with a ShapeNet synset
    classes = [c for c in table if c in (manifest["classes"] or table)]
    size = int(manifest["size"])
    index = index_tree(tree, classes, {synset: cls for cls, synset in table.items()})
    _log_bad_names(index, inputs.log)
    codec = manifest["codec"]
    batches, kept = plan_batches(index, int(manifest["per_class"]), int(manifest["seed"]), size, codec,
                                 render_class_number)
    if not batches:
        raise InputError("no Render-for-CNN images ({synset}/{md5}/{synset}_{md5}_a.._e.._t.._d...png)", path=tree,
                         hint="check --root; `posepipe synth renderforcnn` writes a synthetic tree")
    unreadable = []

    def skip(error: str) -> None:
        if manifest["strict"]:
            raise InputError(error)
        inputs.log(f"warning: skipped {error}")
        unreadable.append(error)

    # on leaving: the workers stopped, their shard files (worker processes) removed, then the file closed
    with RenderedWriter(inputs.output, sum(kept.values()), size, codec, stored_root(tree, inputs.workdir)) as writer, \
            handover_for(inputs.output, inputs.runner) as handover:
        results = inputs.runner.map(resize_batch, [replace(batch, handover=handover) for batch in batches],
                                    desc="resizing", unit="batch")
        try:
            written = write_rendered(writer, results, skip)
        finally:
            results.close()
    if not sum(written.values()):
        raise InputError("no readable Render-for-CNN image", path=tree)
    return {"summary": _summary(written, index, classes, size, len(unreadable)),
            "attrs": {"images": sum(written.values()), "bad_names": index.bad_count}}


STAGE = Stage(
    name="prepare-renderforcnn",
    version=2,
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
        Option(("--codec",), "codec", "Lossless codec of the stored images: lz4 (default), zstd, gzip or none.",
               choices=CODECS),
        Option(("--strict",), "strict", "Stop at the first unreadable image (exit status 2).", is_flag=True),
    ),
    checks={
        "per_class": Check(min=0),
        "size": Check(min=8, max=4096),
        "codec": Check(choices=CODECS),
        "classes": Check(types=(list,), choices=tuple(synset_table())),
    },
    examples="""
posepipe prepare renderforcnn                  # WORKDIR/data/renderforcnn
posepipe prepare renderforcnn --root ~/RenderForCNN/data --per-class 20000
""",
)
