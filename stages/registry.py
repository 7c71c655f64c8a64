"""The stages of posepipe: the table that :mod:`posepipe.core.registry` reads (``REGISTRY``).

One row per stage: its name (the ``name`` of the module's ``STAGE``), its module, its command path
and its one-line summary. The summary is written here only, not on the ``Stage``: ``posepipe --help``
lists every summary, and reading them from the stage modules would import their libraries (h5py,
OpenCV, trimesh, scipy, matplotlib: seconds) where the table alone imports nothing. The command's
own help (``posepipe crop --help``) starts with the same line.

The rows are in chain order, the order ``posepipe --help`` lists the commands in; ``posepipe run``
derives its order from the ``upstream`` names each stage declares (:meth:`Registry.chain`), this
order breaking ties. A new stage: a module defining ``STAGE = Stage(...)`` and a row here. The rows with
``in_chain=False`` (ObjectNet3D's synth and prepare) are run by their commands: `posepipe run` follows
the Pascal3D+ chain.
"""

from __future__ import annotations

from posepipe.core.registry import Entry, Registry

REGISTRY = Registry((
    Entry("synth-pascal3d", "posepipe.stages.synth_pascal3d", ("synth", "pascal3d"),
          "Write a synthetic dataset in the PASCAL3D+ release 1.1 on-disk format."),
    Entry("synth-objectnet3d", "posepipe.stages.synth_objectnet3d", ("synth", "objectnet3d"),
          "Write a synthetic dataset in the ObjectNet3D release layout.", in_chain=False),
    Entry("prepare-pascal3d", "posepipe.stages.prepare_pascal3d", ("prepare", "pascal3d"),
          "Read a PASCAL3D+ release (annotations, CAD models, splits) into annotations.h5."),
    Entry("synth-renderforcnn", "posepipe.stages.synth_renderforcnn", ("synth", "renderforcnn"),
          "Rebuild Render-for-CNN's rendered training set from ShapeNet (or built-in) models, in its layout."),
    Entry("prepare-renderforcnn", "posepipe.stages.prepare_renderforcnn", ("prepare", "renderforcnn"),
          "Index and resize Render-for-CNN images into rendered.h5."),
    Entry("prepare-objectnet3d", "posepipe.stages.prepare_objectnet3d", ("prepare", "objectnet3d"),
          "Read an ObjectNet3D release (annotations, CAD models, splits) into annotations.h5.", in_chain=False),
    Entry("crop", "posepipe.stages.crop", ("crop",),
          "Cut the ground-truth boxes of the selected objects into crops.h5."),
    Entry("jitter", "posepipe.stages.jitter", ("jitter",),
          "3D pose jittering through CAD-point homographies into jitter.h5."),
    Entry("dictionary", "posepipe.stages.dictionary", ("dictionary",),
          "K-Means pose dictionaries, labels and soft labels."),
    Entry("train", "posepipe.stages.train", ("train",),
          "Train one of the paper's models (re, rg, c, mg+, ...) on rendered and jittered real images."),
    Entry("evaluate", "posepipe.stages.evaluate", ("evaluate",),
          "Predict and score a run: MedErr, Acc_pi/6 per class over trials; detection AP, ARP, AVP."),
    Entry("report", "posepipe.stages.report", ("report",),
          "Tables and figures of every evaluated run, beside the paper's numbers (report.md, index.html)."),
))
