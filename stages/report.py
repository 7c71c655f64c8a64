"""``posepipe report [RUN[,RUN...]]``: tables and figures of evaluated runs beside the paper's numbers.

Reference (inputs, outputs and every stored field): ``docs/evaluate.md``, section
"Reference: `posepipe report`".

Convention: MedErr in degrees, Acc_pi/6 and detection metrics as fractions; the paper's
    numbers are in its rotation form, convention paper (posepipe.geometry); ours in the
    convention each table names.
"""

from __future__ import annotations

from pathlib import Path

from posepipe.core.errors import InputError
from posepipe.core.stage import Argument, Check, Option, Stage
from posepipe.evaluation.metrics import ERRORS
from posepipe.evaluation.test_sets import NAMES as TEST_SETS
from posepipe.evaluation.test_sets import folder_name
from posepipe.io import contracts as C
from posepipe.io.runs import HISTORY_FILE, trial_dirs
from posepipe.names import CONVENTION_CHOICES as CONVENTIONS
from posepipe.report.config import ReportConfig
from posepipe.report.document import EVALUATION, HISTORY, build_report, load_evaluations, write_report


def _parse_runs(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _evaluation_folders(manifest, workdir: Path) -> list[Path]:
    folder = folder_name(manifest["split"], manifest["test_set"], manifest["error"])
    if manifest["runs"]:
        return [Path(workdir) / C.EVALUATIONS / name / folder for name in manifest["runs"]]
    return sorted(p.parent for p in Path(workdir).glob(f"{C.EVALUATIONS}/*/{folder}/{C.METRICS}"))


def _inputs(manifest, workdir: Path) -> dict[str, Path]:
    workdir = Path(workdir)
    folders = _evaluation_folders(manifest, workdir)
    if not folders:
        what = f"split {manifest['split']!r}, test set {manifest['test_set']}, {manifest['error']} error"
        raise InputError(f"no evaluations of {what} to report", path=workdir / C.EVALUATIONS,
                         hint=C.first_hint("evaluations", "RUN"))
    paths = {f"{EVALUATION}{f.parent.name}": f for f in folders}
    for f in folders:
        for trial in trial_dirs(workdir / C.RUNS / f.parent.name):
            if (trial / HISTORY_FILE).exists():
                paths[f"{HISTORY}{f.parent.name}-{trial.name}"] = trial / HISTORY_FILE
    wanted = ["dictionary", "jitter"]
    if manifest["jitter_preview"] > 0 and (workdir / C.JITTER).exists():
        wanted.append("annotations")
    if manifest["gallery"]:  # the error gallery's crops, CAD models, cameras and object attributes
        wanted += ["crops", "annotations"]
    for name in wanted:
        if (workdir / C.contract(name).file).exists():
            paths[name] = workdir / C.contract(name).file
    return paths


def run(manifest: dict, inputs) -> dict:
    """The report of the evaluations of ``inputs.paths`` (:mod:`posepipe.report.document`)."""
    config = ReportConfig.from_manifest(manifest)
    report = build_report(config, load_evaluations(inputs.paths), inputs.paths, inputs.log)
    write_report(report, Path(inputs.output), config.title)
    return {"summary": report.summary()}


STAGE = Stage(
    name="report",
    version=8,
    run=run,
    output="report",
    inputs=_inputs,
    output_kind="dir",
    upstream=("evaluate",),
    options=(
        Argument("runs", "runs", "Evaluations to report, space or comma separated (default: all).",
                 required=False, parse=_parse_runs, multiple=True),
        Option(("--split",), "split", "Split of the evaluations (default test).", metavar="SPLIT"),
        Option(("--test-set",), "test_set", "Test set of the evaluations (default voc12val-easy).", choices=TEST_SETS),
        Option(("--error",), "error", "Error measure of the evaluations (default geodesic).", choices=ERRORS),
        Option(("--convention",), "convention", "Conventions whose tables are shown.", choices=CONVENTIONS),
        Option(("--paper/--no-paper",), "paper", "Show the paper's published numbers."),
        Option(("--title",), "title", "Title of the report.", metavar="TEXT"),
        Option(("--gallery/--no-gallery",), "gallery", "Show the error gallery and the error breakdowns."),
    ),
    checks={"convention": Check(choices=CONVENTIONS), "test_set": Check(choices=TEST_SETS),
            "error": Check(choices=ERRORS), "dpi": Check(min=20, max=600),
            "jitter_preview": Check(min=0, max=90), "runs": Check(types=(list,))},
    examples="""
posepipe report
posepipe report mg+-axis-angle rg-axis-angle
posepipe report --convention paper --no-paper
posepipe report --test-set posecontrast         # the evaluations made with --test-set posecontrast
""",
)
