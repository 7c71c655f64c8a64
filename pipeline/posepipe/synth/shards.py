"""A resumable image tree: each model's folder installed whole, a list of the finished models.

``synth renderforcnn`` writes into a work folder that outlives a killed run (the stage's scratch
folder, one per cache key): a model's images go into a hidden folder beside their final place,
which one rename makes the model's folder, and then one line of ``done.tsv`` records the model
(its planned and written images, empty renders, duplicates, scaled backgrounds, or why it was
skipped). A rerun with the same settings reads ``done.tsv`` and renders only the other models; a
model folder without its line (a kill between the rename and the line) is rendered again. When
every model is done, :meth:`ShardStore.move_into` moves the tree into the stage's output.

Layout of the work folder: ``plan.json`` (models and images planned), ``done.tsv``,
``tree/syn_images_cropped_bkg_overlaid/<synset>/<model>/*.jpg``.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from posepipe.core.files import write_bytes_atomically
from posepipe.pascal3d.layout import RENDERFORCNN_DIR
from posepipe.synth.renderforcnn import ShardResult

DONE = "done.tsv"
PLAN = "plan.json"
PARTIAL = ".partial-"


@dataclass(frozen=True)
class Done:
    """One finished model of ``done.tsv``."""

    synset: str
    model_id: str
    planned: int
    images: int
    empty: int
    duplicates: int
    scaled: int
    error: str

    def line(self) -> str:
        error = " ".join(self.error.split()) or "-"
        return (f"{self.synset}\t{self.model_id}\t{self.planned}\t{self.images}\t{self.empty}\t{self.duplicates}\t"
                f"{self.scaled}\t{error}\n")

    @classmethod
    def parse(cls, line: str) -> Done | None:
        parts = line.rstrip("\n").split("\t")
        if len(parts) != 8:
            return None
        try:
            planned, images, empty, duplicates, scaled = (int(p) for p in parts[2:7])
        except ValueError:
            return None
        return cls(parts[0], parts[1], planned, images, empty, duplicates, scaled, "" if parts[7] == "-" else parts[7])


def read_done(path: Path) -> dict[tuple[str, str], Done]:
    """The complete lines of ``done.tsv`` (a line cut by a kill is ignored)."""
    if not path.exists():
        return {}
    out = {}
    with open(path) as fh:
        for line in fh:
            if not line.endswith("\n"):
                break
            entry = Done.parse(line)
            if entry is not None:
                out[(entry.synset, entry.model_id)] = entry
    return out


def _drop_cut_line(path: Path) -> None:
    """Cut ``done.tsv`` after its last newline: a line a kill cut short would run into the next."""
    if not path.exists():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as fh:
            fh.truncate(data.rfind(b"\n") + 1)


class ShardStore:
    """The work folder of one run (see the module docstring)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.tree = self.folder / "tree" / RENDERFORCNN_DIR

    def open(self, models: int, images: int) -> dict[tuple[str, str], Done]:
        """Create or reopen the folder: clear half-written model folders and model folders without
        a line; returns the models already done."""
        self.tree.mkdir(parents=True, exist_ok=True)
        plan = self.folder / PLAN
        if not plan.exists():
            write_bytes_atomically(plan, json.dumps({"models": models, "images": images}).encode())
        _drop_cut_line(self.folder / DONE)
        done = read_done(self.folder / DONE)
        for synset_dir in sorted(p for p in self.tree.iterdir() if p.is_dir()):
            for model_dir in sorted(p for p in synset_dir.iterdir() if p.is_dir()):
                if model_dir.name.startswith(PARTIAL) or (synset_dir.name, model_dir.name) not in done:
                    shutil.rmtree(model_dir)
        return done

    def install(self, result: ShardResult) -> Done:
        """Write a model's images into a hidden folder, rename it into place, add its line."""
        ref = result.model
        entry = Done(ref.synset, ref.model_id, result.planned, len(result.files), result.empty, result.duplicates,
                     result.scaled, result.error or "")
        if result.files:
            final = self.tree / ref.synset / ref.model_id
            partial = final.with_name(f"{PARTIAL}{ref.model_id}-{os.getpid()}")
            partial.mkdir(parents=True)
            for name, data in result.files:
                with open(partial / name, "wb") as fh:
                    fh.write(data)
            os.replace(partial, final)
        with open(self.folder / DONE, "a") as fh:
            fh.write(entry.line())
        return entry

    def move_into(self, output: Path) -> None:
        """Move the finished tree into ``output`` (a rename; a copy across file systems)."""
        target = Path(output) / RENDERFORCNN_DIR
        try:
            os.replace(self.tree, target)
        except OSError:
            shutil.move(str(self.tree), str(target))


def progress(folder: Path) -> tuple[int, int] | None:
    """``(images done, images planned)`` of a work folder, or None when there is none."""
    plan = Path(folder) / PLAN
    if not plan.exists():
        return None
    try:
        total = int(json.loads(plan.read_text())["images"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return sum(d.planned for d in read_done(Path(folder) / DONE).values()), total
