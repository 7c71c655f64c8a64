"""The report as one document: its sections in order, built from the evaluations and the work
directory's other files, and written as Markdown, HTML, figures and two JSON files.

:func:`build_report` puts the headline first (which run is better, and how clearly, against
the paper's orderings), then the ground-truth-box tables and figures per convention, the
detections, azimuths, the error gallery, training curves, pose dictionaries, jitter and the
paper's own numbers; :func:`write_report` writes ``report.md``, ``index.html``,
``figures/*.png``, ``numbers.json`` and ``ranking.json`` (schemas in docs/evaluate.md).

``paths``: the report stage's inputs by name (``evaluation-<name>``, ``history-<name>-trial-<i>``,
``dictionary``, ``jitter``, ``annotations``, ``crops``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posepipe.core.errors import InputError, PosepipeError
from posepipe.evaluation.metrics import ACC, MEDERR, METRICS
from posepipe.evaluation.sources import error_key
from posepipe.io import contracts as C
from posepipe.pascal3d.layout import class_order, short_name
from posepipe.report import figures as F
from posepipe.report import readers as R
from posepipe.report.config import ReportConfig
from posepipe.report.html import Block, Figure, Heading, Text, to_html, to_markdown
from posepipe.report.tables import (
    PAPER_SOURCE,
    Evaluation,
    RankedModel,
    Table,
    ablation_groups,
    ablation_table,
    category_table,
    conventions_table,
    count_note,
    detection_table,
    is_pascal3d,
    load_evaluation,
    nested_table,
    paper_claims,
    paper_claims_table,
    paper_results,
    paper_table,
    published_table,
    quantization_table,
    ranking,
    ranking_table,
    side_by_side_conventions,
    split_table,
    table_classes,
)

EVALUATION, HISTORY = "evaluation-", "history-"  # prefixes of the stage's input names


@dataclass
class Report:
    """The blocks of the report in order (tables, texts, headings, figures), its figures, and
    the ranking and paper orderings per convention (``ranking.json``)."""

    evaluations: list[Evaluation]
    blocks: list[Block] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    rankings: dict = field(default_factory=dict)
    claims: dict = field(default_factory=dict)

    def add(self, *blocks: Block | None) -> None:
        """Append the blocks that exist (a table builder returns None when it has nothing)."""
        self.blocks += [b for b in blocks if b is not None]

    def measured(self, evaluations: list[Evaluation], *tables: Table | None) -> None:
        """Append tables of ``evaluations``, each with their test set and object count beside
        its title (:func:`posepipe.report.tables.count_note`)."""
        for table in tables:
            if table is not None:
                table.count = count_note(evaluations)
                self.blocks += split_table(table)

    def figure(self, name: str, caption: str, png: bytes | None) -> None:
        if png is not None:
            fig = Figure(name, caption, png)
            self.figures.append(fig)
            self.blocks.append(fig)

    def summary(self) -> str:
        tables = sum(1 for b in self.blocks if hasattr(b, "rows"))
        return f"report of {len(self.evaluations)} evaluation(s): {tables} tables, {len(self.figures)} figures"


# --------------------------------------------------------------------------- reading

def load_evaluations(paths: dict[str, Path]) -> list[Evaluation]:
    """Every ``evaluation-<name>`` folder of ``paths``, in order; an unreadable ``metrics.json``
    is one error line."""
    evaluations = []
    for name, path in paths.items():
        if not name.startswith(EVALUATION):
            continue
        try:
            evaluations.append(load_evaluation(path))
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read metrics.json: {exc}", path=path / C.METRICS,
                             hint=C.rerun_hint("evaluations")) from None
    return evaluations


def evaluation_errors(evaluation: Evaluation, convention: str) -> np.ndarray | None:
    """Every trial's errors in ``convention``, one after the other (for the CDF)."""
    parts = evaluation.predictions.per_trial(error_key(convention)) if evaluation.predictions else []
    return np.concatenate(parts) if parts else None


def ranked_model(evaluation: Evaluation, convention: str) -> RankedModel | None:
    """An evaluation's per-trial errors for the ranking (None without predictions or a MedErr)."""
    block = evaluation.block(convention) or {}
    mean = block.get("mean") or {}
    mederr = (mean.get(MEDERR) or {}).get("mean")
    predictions = evaluation.predictions
    if mederr is None or predictions is None:
        return None
    trials = predictions.per_trial(error_key(convention))
    if not trials:
        return None
    info = evaluation.metrics.get("run_info") or {}
    return RankedModel(label=evaluation.label, errors=np.stack(trials), classes=predictions.classes,
                       objects=predictions.object, mederr=float(mederr), acc=(mean.get(ACC) or {}).get("mean"),
                       model=info.get("model"), factors=info.get("factors") or {}, steps=info.get("steps"))


def _azimuths(evaluation: Evaluation):
    """True and trial-0 predicted azimuths (degrees), or None."""
    predictions = evaluation.predictions
    if (predictions is None or "true_azimuth" not in predictions.truth or not predictions.trials
            or "azimuth" not in predictions.trials[0]):
        return None
    return predictions.truth["true_azimuth"], predictions.trials[0]["azimuth"]


def numbers(evaluations: list[Evaluation]) -> dict:
    """What the tables show, per evaluation (from metrics.json), for readers and tests."""
    out = {}
    for e in evaluations:
        entry = {}
        for convention, block in (e.metrics.get("metrics") or {}).items():
            entry[convention] = {"per_class": block.get("per_class"), "mean": block.get("mean")}
        det = e.metrics.get("detection")
        if det:
            entry["detection"] = {c: {"per_class": b.get("per_class"), "mean": b.get("mean")}
                                  for c, b in (det.get("per_convention") or {}).items()}
        out[e.name] = entry
    return out


# --------------------------------------------------------------------------- the sections

def build_report(config: ReportConfig, evaluations: list[Evaluation], paths: dict[str, Path],
                 log: Callable[[str], None]) -> Report:
    """Every section of the report, in order."""
    report = Report(evaluations)
    present = [c for c in config.conventions if any(e.block(c) for e in evaluations)]
    recorded = {(e.metrics.get("test_set") or {}).get("name") for e in evaluations}
    test_set = recorded.pop() if len(recorded) == 1 and None not in recorded else config.test_set
    report.add(Text(f"{len(evaluations)} evaluation(s) of split {config.split!r}, test set {test_set} "
                    f"({config.error} error): "
                    + ", ".join(e.label for e in evaluations)
                    + ". Our numbers are measured on this work directory's data; the paper's numbers "
                      "(where shown) were measured on the real Pascal3D+ test set."))
    report.add(_dataset_text(evaluations))
    _ranking_section(report, present)
    _ground_truth_sections(report, config, present)
    _detection_section(report, config)
    polar = [(e.label, *az) for e in evaluations if (az := _azimuths(e)) is not None]
    if polar:
        report.add(Heading("Azimuth"))
        report.figure("azimuth-polar.png", "Predicted against true azimuth (trial 0)",
                      F.azimuth_polar(polar, config.dpi))
    if config.gallery:
        try:
            _error_sections(report, paths, config.dpi)
        except (PosepipeError, OSError, KeyError, ValueError, IndexError) as exc:  # a damaged crops/annotations file
            log(f"error gallery left out: {exc}")
    _training_section(report, paths, config.dpi)
    if "dictionary" in paths:
        table = quantization_table(R.quantization_floors(paths["dictionary"]) or {})
        if table:
            report.add(Heading("Pose dictionaries"), table)
    if "jitter" in paths:
        _jitter_section(report, config, paths, log)
    # the paper's tables are Pascal3D+'s: left out of a report of other data sets' runs alone
    if config.paper and (not evaluations or any(is_pascal3d(e) for e in evaluations)):
        _paper_section(report)
    return report


def _dataset_text(evaluations: list[Evaluation]) -> Text | None:
    """The data set of evaluations that are not Pascal3D+'s and their classes (the columns of
    the per-class tables); None where all are Pascal3D+'s."""
    others = [e for e in evaluations if not is_pascal3d(e)]
    if not others:
        return None
    names = sorted({str(e.metrics.get("dataset")) for e in others})
    classes = table_classes(evaluations)
    listed = max(len(e.metrics.get("dataset_classes") or []) for e in others)
    return Text(f"Data set: {', '.join(names)}; the per-class tables show the {len(classes)} classes these runs "
                f"score (of {listed} in its class list): {', '.join(classes)}. The paper's published numbers are "
                "Pascal3D+'s: they are neither set beside these runs nor shown.")


def _ranking_section(report: Report, present: list[str]) -> None:
    """The headline: which run is better, and how clearly, and the paper's orderings."""
    for convention in present:
        ranked = [r for e in report.evaluations if (r := ranked_model(e, convention)) is not None]
        if len(ranked) > 1:
            if not report.rankings:
                report.add(Heading("Ranking of the runs and the paper's orderings (ground-truth boxes)"))
            scored = [e for e in report.evaluations if ranked_model(e, convention) is not None]
            report.rankings[convention] = ranking(ranked)
            report.measured(scored, ranking_table(report.rankings[convention], convention))
            report.claims[convention] = paper_claims(ranked)
            report.measured(scored, paper_claims_table(report.claims[convention], convention))


def _ground_truth_sections(report: Report, config: ReportConfig, present: list[str]) -> None:
    evaluations, dpi = report.evaluations, config.dpi
    if present:
        report.add(Heading("Ground-truth boxes, both conventions side by side"))
        report.measured(evaluations, *(conventions_table(evaluations, metric) for metric in METRICS))
        if config.paper:
            report.measured(evaluations, *(side_by_side_conventions(evaluations, metric) for metric in METRICS))
    for convention in present:
        report.add(Heading(f"Ground-truth boxes, {convention} convention"))
        scored = [e for e in evaluations if e.block(convention)]
        report.measured(scored, *(category_table(evaluations, convention, metric) for metric in METRICS))
        series = [(e.label, e.block(convention)) for e in scored]
        report.figure(f"bars-mederr-{convention}.png",
                      f"MedErr per category ({convention} convention), std over trials",
                      F.category_bars(series, MEDERR, convention, dpi))
        report.figure(f"bars-acc-{convention}.png", f"Acc_pi/6 per category ({convention} convention)",
                      F.category_bars(series, ACC, convention, dpi))
        report.figure(f"cdf-{convention}.png", f"Cumulative distribution of errors ({convention} convention)",
                      F.error_cdf([(e.label, evaluation_errors(e, convention)) for e in scored], convention, dpi))
        groups = ablation_groups(scored)
        if groups:
            report.add(Heading(f"Ablations, {convention} convention", 3))
            for factor, members in groups:
                report.measured(members, *(ablation_table(factor, members, convention, metric) for metric in METRICS))


def _detection_section(report: Report, config: ReportConfig) -> None:
    with_detections = [e for e in report.evaluations if e.metrics.get("detection")]
    if with_detections:
        report.add(Heading("Detected boxes"))
        for e in with_detections:
            report.measured([e], *(detection_table(e, convention) for convention in config.conventions))


def _error_sections(report: Report, paths: dict[str, Path], dpi: int) -> None:
    """Where the errors come from (camera convention, trial 0): the gallery of the best
    evaluation, errors against object attributes, near-180-degree shares (posepipe.report.gallery)."""
    from posepipe.report import gallery as G

    scored = [e for e in report.evaluations if e.block("camera")]
    means = [((e.block("camera").get("mean") or {}).get(MEDERR) or {}).get("mean") for e in scored]
    ranked = [e for m, e in sorted(((m, e) for m, e in zip(means, scored) if m is not None),
                                   key=lambda t: (t[0], t[1].name))]
    if not ranked:
        return
    annotations = paths.get("annotations")
    report.add(Heading("Where the errors come from"))
    best = ranked[0]
    if "crops" in paths:
        cases = G.gallery_cases(best.predictions, paths["crops"], annotations)
        if cases:
            report.add(Text(f"Error gallery of the best evaluation by mean MedErr (camera convention), "
                            f"{best.label}: the worst and the median test object of each class, the CAD "
                            "model's silhouette outline at the true pose (green) and the predicted pose (red); "
                            "angles az/el/theta in degrees."))
        for cls in dict.fromkeys(c.cls for c in cases):
            report.figure(f"gallery-{cls}.png", f"Error gallery, {cls} ({best.label})",
                          G.gallery_figure(cases, cls, dpi))
    predictions = [(e, p) for e in ranked if (p := G.trial_zero(e.predictions)) is not None]
    if annotations is not None and predictions:
        series = [(e.label, p["error"], G.attributes(annotations, p["object"]), p["true_azimuth"])
                  for e, p in predictions]
        report.figure("errors-by-attribute.png", "Median error (camera convention, trial 0) by occlusion, "
                                                 "truncation, object size and true azimuth",
                      G.attribute_figure(series, dpi))
    shares = [(e.label, G.near_180_shares(p["error"], p["class"])) for e, p in predictions]
    shares = [(label, s) for label, s in shares if s]
    if shares:
        classes = class_order({c for _, s in shares for c in s if c != "mean"})
        table = Table(f"Share of near-180-degree errors (> {G.NEAR_180_DEG:.0f} degrees, camera convention, "
                      "trial 0) per class", ["run"] + [short_name(c) for c in classes] + ["mean"],
                      class_columns=(1, 1 + len(classes)))
        for label, s in shares:
            table.add([label] + [f"{s[c]:.2f}" if c in s else "" for c in classes] + [f"{s['mean']:.3f}"])
        report.measured([e for e, _ in predictions], table)
        report.figure("near-180.png", "Share of near-180-degree errors per class and run",
                      G.near_180_figure(shares, dpi))


def _training_section(report: Report, paths: dict[str, Path], dpi: int) -> None:
    """Training loss of every trial, and the convergence of trial 0 of each run."""
    histories = [(name[len(HISTORY):], R.history_points(path)) for name, path in paths.items()
                 if name.startswith(HISTORY)]
    if any(points for _, points in histories):
        report.add(Heading("Training"))
        report.figure("loss.png", "Training loss per run and trial", F.loss_curves(histories, dpi))
    curves = [(name[len(HISTORY):], R.convergence(path)) for name, path in paths.items()
              if name.startswith(HISTORY) and name.endswith("-trial-0")]
    curves = [(label[:-len("-trial-0")], c) for label, c in curves if c]
    if curves:
        report.figure("convergence.png", "Convergence (trial 0): median error of each training batch (smoothed "
                      "over 15 steps) and, where the run monitored it, the held-out MedErr of the crops of each "
                      "split it measured, against steps", F.convergence_curves(curves, dpi))


def _jitter_section(report: Report, config: ReportConfig, paths: dict[str, Path], log: Callable[[str], None]) -> None:
    validations = R.jitter_validation(paths["jitter"])
    preview = None
    if config.jitter_preview > 0:
        try:
            preview = R.jitter_preview(paths["jitter"], paths.get("annotations"), config.jitter_preview, config.dpi)
        except (PosepipeError, OSError, KeyError, ImportError) as exc:
            log(f"jitter preview left out: {exc}")
    if validations or preview is not None:
        report.add(Heading("3D pose jittering"))
    for name, data in validations:
        table = nested_table(f"Jitter validation ({name}): keypoint error in patch pixels and silhouette IoU "
                             "of warped samples against true re-renders", data)
        if table is not None:
            table.count = "not a test set: jittered training samples against their re-renders"
        report.add(table)
    report.figure("jitter-preview.png", "Jittered samples of one object (offsets in degrees)", preview)


def _paper_section(report: Report) -> None:
    report.add(Heading("The paper's published numbers (real Pascal3D+)"))
    report.add(Text(f"From {PAPER_SOURCE}, measured on the real Pascal3D+ test set (Pascal VOC 2012 val, "
                    "ground-truth boxes, objects neither truncated nor occluded; the paper's released code keeps "
                    "difficult ones: test set voc12val-easy-with-difficult), mean of three trials, in the "
                    "paper's rotation form Rz(theta) Rx(elevation) Rz(azimuth), which is not the camera "
                    "rotation of the Pascal3D+ camera model: compare with our paper-convention tables."))
    for table_name in dict.fromkeys(r["table"] for r in paper_results()):
        report.add(*(paper_table(table_name, metric) for metric in METRICS))
    report.add(Text("Later methods' published numbers, from posepipe/data/published_results.csv: each with how its "
                    "errors were measured and on which objects (sets and counts differ between papers: "
                    "docs/evaluate.md, \"Test sets\")."))
    report.add(*(published_table(metric) for metric in METRICS))


# --------------------------------------------------------------------------- writing

def write_report(report: Report, out: Path, title: str) -> None:
    """``report.md``, ``index.html`` (figures embedded), ``figures/*.png``, ``numbers.json`` and
    ``ranking.json`` into the folder ``out``."""
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for fig in report.figures:
        (out / "figures" / fig.name).write_bytes(fig.png)
    (out / "report.md").write_text(to_markdown(title, report.blocks))
    (out / "index.html").write_text(to_html(title, report.blocks))
    (out / "numbers.json").write_text(json.dumps(numbers(report.evaluations), indent=1, sort_keys=True) + "\n")
    (out / "ranking.json").write_text(json.dumps({"ranking": report.rankings, "paper_orderings": report.claims},
                                                 indent=1, sort_keys=True) + "\n")
