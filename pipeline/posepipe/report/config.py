"""The report stage's settings as one typed, frozen object, built once from the effective manifest.

``stages/report.py`` builds a :class:`ReportConfig` with :meth:`ReportConfig.from_manifest` and
hands it to :func:`posepipe.report.document.build_report`; nothing below the stage reads the
manifest. Keys, types and ranges: ``manifests/report.toml``, checked by the manifest machinery
(:mod:`posepipe.core.manifest`).
"""

from __future__ import annotations

from dataclasses import dataclass

from posepipe.evaluation.test_sets import folder_name
from posepipe.names import conventions_of


@dataclass(frozen=True)
class ReportConfig:
    runs: tuple[str, ...]  # the evaluations to report (empty: every one of the split)
    split: str
    test_set: str  # the evaluations' test set and error measure: their folder evaluations/<run>/<folder>/
    error: str
    convention: str  # camera | paper | both: the conventions whose tables are shown
    paper: bool  # the paper's published numbers beside ours
    title: str
    dpi: int
    jitter_preview: int  # samples of the jitter preview (0: none)
    gallery: bool  # the error gallery and the error breakdowns

    @classmethod
    def from_manifest(cls, manifest: dict) -> ReportConfig:
        return cls(runs=tuple(manifest["runs"]), split=manifest["split"], test_set=manifest["test_set"],
                   error=manifest["error"], convention=manifest["convention"],
                   paper=manifest["paper"], title=manifest["title"], dpi=int(manifest["dpi"]),
                   jitter_preview=int(manifest["jitter_preview"]), gallery=manifest["gallery"])

    @property
    def folder(self) -> str:
        """The evaluations' folder name under ``evaluations/<run>/``
        (:func:`posepipe.evaluation.test_sets.folder_name`)."""
        return folder_name(self.split, self.test_set, self.error)

    @property
    def conventions(self) -> list[str]:
        """The conventions whose tables are shown (:func:`posepipe.names.conventions_of`)."""
        return conventions_of(self.convention)
