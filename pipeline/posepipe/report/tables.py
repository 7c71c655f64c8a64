"""Tables of the report, shaped like the paper's: per-category MedErr / Acc_pi/6 rows per model.

A :class:`Table` is plain data (header, rows of cells, bold flags); :mod:`posepipe.report.html`
renders it as Markdown and HTML. Every number comes from an evaluation's ``metrics.json``
(see ``stages/evaluate.py``) or from the paper's published numbers shipped in
``pipeline/posepipe/data/paper_results.csv``.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np

from posepipe.core.tables import fmt_stat
from posepipe.evaluation.metrics import (
    ACC,
    GEODESIC,
    LOWER_IS_BETTER,
    MEDERR,
    SPECTRAL_NORM,
    mederr_bootstrap,
    paired_difference,
    replicates_standard_error,
)
from posepipe.evaluation.sources import EvaluatedPredictions, read_evaluated_predictions
from posepipe.evaluation.test_sets import count_line
from posepipe.io.contracts import PREDICTIONS
from posepipe.io.runs import FACTORS, PAPER_LABELS
from posepipe.names import CONVENTIONS
from posepipe.pascal3d.layout import CLASSES, PASCAL3D, SHORT_NAMES, class_order, common_dataset_classes, short_name

DIGITS = {MEDERR: 1, ACC: 2}
MEAN_DIGITS = {MEDERR: 2, ACC: 3}
# A per-class table of more classes is split into parts of this many class columns (the paper's 12)
MAX_CLASS_COLUMNS = 12


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]] = field(default_factory=list)
    bold: list[list[bool]] = field(default_factory=list)
    note: str = ""
    count: str = ""  # the test set and its number of objects, shown beside the title (:func:`count_note`)
    # (first, end) of the per-class columns of the header: :func:`split_table` splits many of them
    class_columns: tuple[int, int] | None = None

    def add(self, cells: list[str], bold: list[bool] | None = None) -> None:
        self.rows.append([str(c) for c in cells])
        self.bold.append(bold or [False] * len(cells))


def split_table(table: Table, width: int = MAX_CLASS_COLUMNS) -> list[Table]:
    """``table``, or, where it has more than ``width`` per-class columns (ObjectNet3D's 100), its
    parts of ``width`` class columns each: every part keeps the leading columns, the last also the
    trailing ones (the mean), titled "(classes i-j of n)"."""
    if table.class_columns is None or table.class_columns[1] - table.class_columns[0] <= width:
        return [table]
    first, end = table.class_columns
    n = end - first
    parts = []
    for start in range(first, end, width):
        stop = min(start + width, end)
        keep = list(range(first)) + list(range(start, stop)) + (list(range(end, len(table.header))) if stop == end
                                                               else [])
        part = Table(f"{table.title} (classes {start - first + 1}-{stop - first} of {n})",
                     [table.header[i] for i in keep], note=table.note if stop == end else "", count=table.count)
        for cells, bold in zip(table.rows, table.bold):
            part.add([cells[i] for i in keep], [bold[i] for i in keep])
        parts.append(part)
    return parts


def is_pascal3d(evaluation: Evaluation) -> bool:
    """Whether an evaluation is of Pascal3D+ (its ``metrics.json`` names no other data set)."""
    return evaluation.metrics.get("dataset", PASCAL3D) == PASCAL3D


def table_classes(evaluations: list[Evaluation]) -> list[str]:
    """The class columns of a per-class table of ``evaluations``: Pascal3D+'s 12 (the paper's
    columns) where every evaluation is of Pascal3D+, else the classes they score, in their data
    set's order (``metrics.json``'s ``dataset_classes``)."""
    if all(is_pascal3d(e) for e in evaluations):
        return list(CLASSES)
    held = set()
    for e in evaluations:
        for block in (e.metrics.get("metrics") or {}).values():
            held |= set((block or {}).get("per_class") or {})
        detection = e.metrics.get("detection") or {}
        for block in (detection.get("per_convention") or {}).values():
            held |= set((block or {}).get("per_class") or {})
    return class_order(held, common_dataset_classes(tuple(e.metrics.get("dataset_classes") or CLASSES)
                                                    for e in evaluations))


def fmt_value(value, digits: int) -> str:
    return "-" if value is None else f"{float(value):.{digits}f}"


@dataclass
class Evaluation:
    """One ``evaluations/<name>/<split>/`` folder: its metrics.json and where it lies."""

    name: str
    folder: Path
    metrics: dict

    @property
    def label(self) -> str:
        info = self.metrics.get("run_info") or {}
        label = info.get("label")
        return f"{self.name} ({label})" if label and label != self.name else self.name

    def block(self, convention: str) -> dict | None:
        return (self.metrics.get("metrics") or {}).get(convention)

    @cached_property
    def predictions(self) -> EvaluatedPredictions | None:
        """The folder's ``predictions.h5``, read once for every table and figure; None when it is
        missing or unreadable (the report then leaves the evaluation out where it needs them)."""
        try:
            return read_evaluated_predictions(self.folder / PREDICTIONS)
        except (OSError, KeyError):
            return None


ERROR_NOTES = {SPECTRAL_NORM: "spectral-norm evaluator (Render-for-CNN's ||logm(R1' R2)||_2 / sqrt(2)): angles "
                              "sqrt(2) too small, Acc_pi/6 counts errors under 42.4 degrees; not the geodesic"}


def count_note(evaluations: list[Evaluation]) -> str:
    """The line beside a table of ``evaluations``: their test set and number of objects
    (``test set voc12val-easy: 2113 objects``; the counts per evaluation where they differ),
    and the evaluator where it is not the geodesic."""
    groups: dict[str, list[str]] = {}
    errors = set()
    for e in evaluations:
        record = e.metrics.get("test_set")
        line = count_line(record) if record else f"test set not recorded: {e.metrics.get('objects')} objects"
        groups.setdefault(line, []).append(e.label)
        errors.add(e.metrics.get("error", GEODESIC))
    if not groups:
        return ""
    text = next(iter(groups)) if len(groups) == 1 else "; ".join(f"{line} ({', '.join(labels)})"
                                                               for line, labels in groups.items())
    notes = [ERROR_NOTES[e] for e in sorted(errors) if e in ERROR_NOTES]
    return "; ".join([text] + notes)


def load_evaluation(folder: Path) -> Evaluation:
    folder = Path(folder)
    return Evaluation(name=folder.parent.name, folder=folder, metrics=json.loads((folder / "metrics.json").read_text()))


def _best(values: list[float | None], lower: bool) -> float | None:
    present = [v for v in values if v is not None]
    if not present:
        return None
    return min(present) if lower else max(present)


def _mean_of(block: dict, metric: str) -> float | None:
    return (block.get("mean") or {}).get(metric, {}).get("mean")


def category_table(evaluations: list[Evaluation], convention: str, metric: str) -> Table | None:
    """Per-category ``metric`` (mean ± std over trials) of every evaluation, sorted by the mean;
    the best value of each column in bold."""
    rows = [(e, e.block(convention)) for e in evaluations]
    rows = [(e, b) for e, b in rows if b]
    if not rows:
        return None
    lower = LOWER_IS_BETTER[metric]
    rows.sort(key=lambda eb: (_mean_of(eb[1], metric) is None,
                              (_mean_of(eb[1], metric) or 0.0) * (1 if lower else -1), eb[0].name))
    unit = "degrees, lower is better" if metric == MEDERR else "fraction under 30 degrees, higher is better"
    classes = table_classes([e for e, _ in rows])
    table = Table(title=f"{metric} per category ({convention} convention; {unit}; mean ± std over trials)",
                  header=["model", "trials"] + [short_name(c) for c in classes] + ["mean"],
                  class_columns=(2, 2 + len(classes)))
    columns = []
    for _, block in rows:
        per_class = block.get("per_class") or {}
        columns.append([(per_class.get(c) or {}).get(metric) for c in classes]
                       + [(block.get("mean") or {}).get(metric)])
    best = [_best([col[i]["mean"] if col[i] else None for col in columns], lower) for i in range(len(classes) + 1)]
    for (e, _block), col in zip(rows, columns):
        cells, bold = [e.label, str(e.metrics.get("trials", ""))], [False, False]
        for i, stat in enumerate(col):
            digits = MEAN_DIGITS[metric] if i == len(classes) else DIGITS[metric]
            cells.append(fmt_stat(stat, digits))
            bold.append(stat is not None and stat.get("mean") is not None and stat["mean"] == best[i]
                        and len(rows) > 1)
        table.add(cells, bold)
    return table


# --------------------------------------------------------------------------- ranking

@dataclass
class RankedModel:
    """One evaluation's test errors for the ranking: ``errors`` (trials, N) degrees of the
    objects ``objects`` (N,) of classes ``classes`` (N,)."""

    label: str
    errors: np.ndarray
    classes: np.ndarray
    objects: np.ndarray
    mederr: float
    acc: float | None
    model: str | None = None
    factors: dict = field(default_factory=dict)
    steps: int | None = None
    _bootstrap: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def bootstrap(self) -> tuple[float, np.ndarray | None]:
        """:func:`posepipe.evaluation.metrics.mederr_bootstrap` of these errors, computed once (a
        model is compared with several others, each on the same draws)."""
        if self._bootstrap is None:
            self._bootstrap = mederr_bootstrap(self.errors, self.classes)
        return self._bootstrap

    def standard_error(self) -> float | None:
        """The bootstrap standard error of this MedErr (posepipe.evaluation.metrics.mederr_standard_error)."""
        return replicates_standard_error(self.bootstrap()[1])


def _difference(better: RankedModel, worse: RankedModel) -> tuple[float, float | None, bool]:
    """MedErr of ``worse`` minus ``better``, its standard error, and whether it was paired (the
    same objects: posepipe.evaluation.metrics.mederr_difference, from each model's replicates)
    or not (the two standard errors in quadrature)."""
    if np.array_equal(better.objects, worse.objects) and np.array_equal(better.classes, worse.classes):
        difference, se = paired_difference(better.bootstrap(), worse.bootstrap())
        return float(difference), se, True
    se_a, se_b = better.standard_error(), worse.standard_error()
    return worse.mederr - better.mederr, (None if se_a is None or se_b is None else float(np.hypot(se_a, se_b))), False


def _clear(difference: float, se: float | None) -> bool:
    """Whether a difference exceeds 2 of its standard errors (a known one)."""
    return bool(se is not None and difference > 2.0 * se)


def _difference_cell(difference: float, se: float | None, paired: bool) -> str:
    """``+2.6 ± 1.5``, marked ``(unpaired)`` when the runs were on different objects."""
    return f"{difference:+.1f}" + ("" if se is None else f" ± {se:.1f}") + ("" if paired else " (unpaired)")


def ranking(models: list[RankedModel]) -> list[dict]:
    """The models sorted by MedErr (lower first), each with its bootstrap standard error and
    the paired difference to the next model (the standard-error convention of
    posepipe.evaluation.metrics): ``clear`` when the next is worse by more than 2 standard
    errors of the difference. Models on different objects are compared unpaired (the standard
    errors combined in quadrature)."""
    models = sorted(models, key=lambda m: (m.mederr, m.label))
    rows = []
    for i, m in enumerate(models):
        row = {"label": m.label, "trials": int(m.errors.shape[0]), MEDERR: m.mederr, ACC: m.acc,
               "standard_error": m.standard_error()}
        if i + 1 < len(models):
            nxt = models[i + 1]
            difference, se, paired = _difference(m, nxt)
            row["next"] = {"label": nxt.label, "difference": float(difference), "standard_error": se,
                           "paired": paired, "clear": _clear(difference, se)}
        rows.append(row)
    return rows


def ranking_table(rows: list[dict], convention: str) -> Table | None:
    if not rows:
        return None
    table = Table(title=f"Ranking by MedErr ({convention} convention; degrees, lower is better): standard errors "
                        "by bootstrap over the test objects, each model against the next one below it",
                  header=["rank", "model", "trials", "MedErr", "SE", ACC, "next model worse by", "clear (> 2 SE)"])
    for i, row in enumerate(rows):
        nxt = row.get("next")
        if nxt is None:
            step, clear = "", ""
        else:
            step = _difference_cell(nxt["difference"], nxt["standard_error"], nxt["paired"])
            clear = "yes" if nxt["clear"] else "no"
        table.add([str(i + 1), row["label"], str(row["trials"]), fmt_value(row[MEDERR], MEAN_DIGITS[MEDERR]),
                   fmt_value(row["standard_error"], 2), fmt_value(row[ACC], MEAN_DIGITS[ACC]), step, clear],
                  [False, i == 0 and len(rows) > 1] + [False] * 6)
    table.note = ("In one line: " + ordering_line(rows) + ' ("<": better by more than 2 standard errors of the '
                  'paired difference; "≈": not distinguishable on these test objects).')
    return table


# The paper's orderings: (the claim, the model its result tables find better, the worse one),
# each one that its own mean MedErr holds (pipeline/posepipe/data/paper_results.csv; tested).
# Not M_G against C (11.44 against 11.31 degrees: C is better there), nor M_X+ against M_X (the
# tables have no M_X).
PAPER_CLAIMS = (
    ("the geodesic loss beats the Euclidean one", "rg", "re"),
    ("Bin & Delta beats regression", "mg", "rg"),
    ("Bin & Delta beats regression", "mg+", "rg"),
    ("Bin & Delta beats classification", "mg+", "c"),
) + tuple(("one Delta per bin beats one Delta", f"{m}+", m) for m in ("ms", "mg", "mr", "mp", "mxp", "mle"))
# "axis-angle beats quaternion": the models for which the paper's representation table finds it
# (R_G 11.63 against 12.20, M_G+ 10.10 against 10.75 degrees); for R_E and M_G it finds the
# quaternion better (14.14 against 15.50, 11.23 against 11.44)
AXIS_ANGLE_CLAIM_MODELS = ("rg", "mg+")
_REPRESENTATION_LABELS = {"axis-angle": "Axis-angle", "quaternion": "Quaternion"}


def paper_mean_mederrs() -> dict[str, float]:
    """The paper's mean MedErr (degrees) by the label of its tables (``M_G+``; a representation
    table's ``M_G / Quaternion``), from the first table that has the label (a table that repeats
    one repeats its value)."""
    means: dict[str, float] = {}
    for row in paper_results():
        if row["metric"] == MEDERR:
            means.setdefault(row["model"], row["mean"])
    return means


def paper_mederr(model: str, representation: str | None = None,
                 means: dict[str, float] | None = None) -> float | None:
    """The paper's mean MedErr (degrees) of ``model`` (our name), from its result tables; with
    ``representation`` (``axis-angle`` or ``quaternion``), from its representation table. None
    where the tables have no such row. ``means``: :func:`paper_mean_mederrs`, read once by a caller
    that asks for many."""
    label = PAPER_LABELS.get(model)
    if label is None:
        return None
    if representation is not None:
        label = f"{label} / {_REPRESENTATION_LABELS[representation]}"
    return (paper_mean_mederrs() if means is None else means).get(label)


# what two runs must share to test a claim: the same representation, features (network and width),
# data and steps
_COMPARABLE = ("repr", "backbone", "width", "data")


def paper_claims(models: list[RankedModel]) -> list[dict]:
    """Each of the paper's orderings that these runs can test: a pair of runs that differ in the
    model only (same representation, backbone and its width, data and training steps; for "axis-angle beats
    quaternion", the same model and everything else but the representation), with the
    difference (worse minus better, degrees: positive where the paper's order holds) and its
    paired standard error (the convention of posepipe.evaluation.metrics)."""
    def key(m: RankedModel, skip=()):
        return tuple(m.factors.get(f) for f in _COMPARABLE if f not in skip) + (m.steps,)

    by_model: dict[tuple, list[RankedModel]] = {}
    for m in models:
        by_model.setdefault((m.model, key(m)), []).append(m)
    pairs = []  # (claim, better run, worse run, the representations of the paper's rows: None for its main tables)
    for claim, better, worse in PAPER_CLAIMS:
        for (model, k), runs in sorted(by_model.items(), key=lambda kv: str(kv[0])):
            others = by_model.get((worse, k), [])
            if model == better and len(runs) == 1 and len(others) == 1:
                pairs.append((claim, runs[0], others[0], (None, None)))
    def twins(m: RankedModel, repr_: str) -> list[RankedModel]:  # the same model and all but the representation
        return [q for q in models if q.model == m.model and q.factors.get("repr") == repr_ and q.steps == m.steps
                and all(q.factors.get(f) == m.factors.get(f) for f in FACTORS if f != "repr")]

    for m in models:  # axis-angle against quaternion: one run on each side, as above
        if m.model in AXIS_ANGLE_CLAIM_MODELS and m.factors.get("repr") == "axis-angle" \
                and len(twins(m, "axis-angle")) == 1 and len(quaternion := twins(m, "quaternion")) == 1:
            pairs.append(("axis-angle beats quaternion", m, quaternion[0], ("axis-angle", "quaternion")))
    means = paper_mean_mederrs()
    rows = []
    for claim, better, worse, (better_repr, worse_repr) in pairs:
        difference, se, paired = _difference(better, worse)
        paper = (paper_mederr(better.model, better_repr, means), paper_mederr(worse.model, worse_repr, means))
        rows.append({"claim": claim, "better": better.label, "worse": worse.label, "steps": better.steps,
                     "paper_better_MedErr": paper[0], "paper_worse_MedErr": paper[1],
                     "better_MedErr": better.mederr, "worse_MedErr": worse.mederr, "difference": difference,
                     "standard_error": se, "paired": paired, "holds": difference > 0,
                     "clear": _clear(difference, se), "clearly_reversed": _clear(-difference, se)})
    return rows


def paper_claims_table(rows: list[dict], convention: str) -> Table | None:
    if not rows:
        return None
    table = Table(title=f"The paper's orderings on these runs ({convention} convention): each pair differs in "
                        "the model only (or only in the representation); MedErr in degrees",
                  header=["the paper finds", "the paper's MedErr", "better", "worse", "steps", "MedErr", "worse by",
                          "verdict"])
    for row in rows:
        verdict = ("holds, clearly (> 2 SE)" if row["clear"] else "reversed, clearly (> 2 SE)"
                   if row["clearly_reversed"] else "holds, within 2 SE" if row["holds"] else "reversed, within 2 SE")
        table.add([row["claim"], f"{row['paper_better_MedErr']:.2f} / {row['paper_worse_MedErr']:.2f}",
                   row["better"], row["worse"], "-" if row["steps"] is None else str(row["steps"]),
                   f"{row['better_MedErr']:.2f} / {row['worse_MedErr']:.2f}",
                   _difference_cell(row["difference"], row["standard_error"], row["paired"]), verdict],
                  [False] * 7 + [row["clear"]])
    table.note = ("The paper's MedErr: the mean of its result tables (better / worse; Pascal3D+'s real test set, "
                  "ResNet-50). SE: the paired bootstrap standard error of the difference (the same test objects, "
                  "the same draws).")
    return table


def ordering_line(rows: list[dict]) -> str:
    """``a < b ≈ c < d``: the ranking with "<" where a model is clearly better than the next."""
    parts = []
    for row in rows:
        parts.append(row["label"])
        nxt = row.get("next")
        if nxt is not None:
            parts.append("<" if nxt["clear"] else "≈")
    return " ".join(parts)


# --------------------------------------------------------------------------- the paper's numbers

PAPER_SOURCE = ("Mahendran, Lu, Ali & Vidal, \"Monocular Object Orientation Estimation using Riemannian "
                "Regression and Classification Networks\"")
# columns of the published-numbers files that are text, not numbers
TEXT_COLUMNS = ("table", "metric", "model", "method", "evaluator", "test_set", "source", "evaluator_source", "note",
                "mean_over")
SPECTRAL_MARK = "\u2020"  # marks the numbers of the spectral-norm evaluator in the published tables
IMPLIED = "\u00d7 \u221a2: the geodesic MedErr it implies (derived here)"
SPECTRAL_NOTE = (f"{SPECTRAL_MARK} measured with Render-for-CNN's spectral-norm evaluator (||logm(R1' R2)||_2 / "
                 "sqrt(2)): its MedErr is sqrt(2) too small and its Acc_pi/6 counts errors under 42.4 degrees, so "
                 "these rows are not comparable with the geodesic ones and never bold; the spectral-norm angle is "
                 "the geodesic one over sqrt(2) for every object, so its medians times sqrt(2) are the geodesic "
                 f"medians (the rows '{IMPLIED}'), while its Acc_pi/6 cannot be corrected.")


def _published(name: str) -> list[dict]:
    """Rows of ``pipeline/posepipe/data/<name>`` (comment lines skipped): the text columns as text, the
    12 short class names and ``mean`` as floats (None where empty)."""
    text = resources.files("posepipe.data").joinpath(name).read_text()
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("#")]
    rows = []
    for row in csv.DictReader(io.StringIO("\n".join(lines))):
        for key in list(row):
            if key not in TEXT_COLUMNS:
                row[key] = float(row[key]) if row[key].strip() else None
        rows.append(row)
    return rows


def paper_results() -> list[dict]:
    """Rows of ``pipeline/posepipe/data/paper_results.csv``: ``table``, ``metric``, ``model``, the 12 short
    class names and ``mean`` (floats), ``evaluator`` and ``evaluator_source``."""
    return _published("paper_results.csv")


def published_results() -> list[dict]:
    """Rows of ``pipeline/posepipe/data/published_results.csv``, later methods' published numbers:
    ``method``, ``metric``, the 12 short class names and ``mean`` (floats or None), ``evaluator``,
    ``test_set``, ``source``, ``evaluator_source``, ``note``."""
    return _published("published_results.csv")


def paper_row(label: str, metric: str, table: str | None = None) -> dict | None:
    """The paper's row of a model label (e.g. ``M_G+``), from ``table`` or the first that has it."""
    for row in paper_results():
        if row["metric"] == metric and row["model"] == label and (table is None or row["table"] == table):
            return row
    return None


def _spectral(row: dict) -> bool:
    return row.get("evaluator") == SPECTRAL_NORM


def _published_rows(table: Table, rows: list[dict], name_key: str, metric: str, extra) -> None:
    """Rows of published numbers: the spectral-norm ones marked and never bold, each spectral
    MedErr followed by its implied geodesic row (times sqrt(2)); ``extra(row)``: trailing cells."""
    keys = [SHORT_NAMES[c] for c in CLASSES] + ["mean"]
    digits = [DIGITS[metric]] * len(CLASSES) + [MEAN_DIGITS[metric]]
    lower = LOWER_IS_BETTER[metric]
    def counted(r: dict, k: str) -> bool:  # a mean over all objects is not the paper's mean over classes
        return not _spectral(r) and r[k] is not None and (k != "mean" or r.get("mean_over", "classes") == "classes")

    best = [_best([r[k] for r in rows if counted(r, k)], lower) for k in keys]
    comparable = sum(not _spectral(r) for r in rows) > 1
    for r in rows:
        mark = f" {SPECTRAL_MARK}" if _spectral(r) else ""
        cells = [fmt_value(r[k], d) for k, d in zip(keys, digits)]
        if r.get("mean_over") == "objects":
            cells[-1] += " (over objects)"
        table.add([r[name_key] + mark] + cells + extra(r),
                  [False] + [comparable and counted(r, k) and r[k] == b for k, b in zip(keys, best)]
                  + [False] * len(extra(r)))
        if _spectral(r) and metric == MEDERR:
            table.add([f"{r[name_key]} {IMPLIED}"]
                      + [fmt_value(None if r[k] is None else r[k] * np.sqrt(2), d) for k, d in zip(keys, digits)]
                      + [""] * len(extra(r)))


# the line beside the published tables: their test objects (docs/evaluate.md, "Test sets")
REAL_EASY_COUNT = 2113  # voc12val-easy on the real release (the real VOC 2012 val labels)
PAPER_COUNT = ("test objects: the paper's, Pascal VOC 2012 val neither truncated nor occluded (the paper prints "
               "no count; its released code keeps difficult objects: voc12val-easy-with-difficult); voc12val-easy "
               f"has {REAL_EASY_COUNT} objects on the real release")
PUBLISHED_COUNT = ("test objects: per row (column 'test objects'); voc12val-easy has "
                   f"{REAL_EASY_COUNT} objects on the real release, 2136 with the coarse-only objects "
                   "(spherical regression), 2108 in Render-for-CNN's reference results")


def paper_table(table_name: str, metric: str) -> Table:
    rows = [r for r in paper_results() if r["table"] == table_name and r["metric"] == metric]
    table = Table(title=f"Paper, table '{table_name}': {metric} (real Pascal3D+, paper's rotation form)",
                  header=["model"] + [SHORT_NAMES[c] for c in CLASSES] + ["mean", "evaluator"],
                  count=PAPER_COUNT)
    _published_rows(table, rows, "model", metric, lambda r: [r.get("evaluator") or "-"])
    if any(_spectral(r) for r in rows):
        table.note = SPECTRAL_NOTE
    return table


def published_table(metric: str) -> Table | None:
    """Later methods' published ``metric`` (``published_results.csv``), each with its evaluator
    and test objects; the sources in the note."""
    rows = [r for r in published_results() if r["metric"] == metric]
    if not rows:
        return None
    table = Table(title=f"Published results of later methods: {metric} (real Pascal3D+, ground-truth boxes; "
                        "empty: not published per category)",
                  header=["method"] + [SHORT_NAMES[c] for c in CLASSES] + ["mean", "evaluator", "test objects"],
                  count=PUBLISHED_COUNT)
    _published_rows(table, rows, "method", metric, lambda r: [r["evaluator"], r["test_set"]])
    sources = "; ".join(f"{r['method']}: {r['source']} (evaluator: {r['evaluator_source']}"
                        + (f"; {r['note']}" if r.get("note") else "") + ")" for r in rows)
    table.note = (SPECTRAL_NOTE + " " if any(_spectral(r) for r in rows) else "") + "Sources: " + sources + "."
    return table


CONVENTION_LABEL = {"camera": "camera convention (the truth)",
                    "paper": "paper's convention (comparable with the paper)"}


def conventions_table(evaluations: list[Evaluation], metric: str) -> Table | None:
    """The mean ``metric`` of every evaluation in the camera convention (the truth) and the
    paper's convention side by side, and the paper's published mean (paper's convention) where
    the run is one of the paper's models: a camera-convention number never stands alone beside
    the paper's column."""
    rows = [e for e in evaluations if e.block("camera") or e.block("paper")]
    if not rows:
        return None
    table = Table(title=f"{metric}, mean over categories: camera and paper's conventions side by side "
                        "(mean ± std over trials)",
                  header=["model", "trials", CONVENTION_LABEL["camera"], CONVENTION_LABEL["paper"],
                          "paper's published (real Pascal3D+, paper's convention)"],
                  note="Compare the paper's column with the paper's-convention column only.")
    for e in rows:
        cells = [e.label, str(e.metrics.get("trials", ""))]
        for convention in CONVENTIONS:
            block = e.block(convention)
            cells.append(fmt_stat((block.get("mean") or {}).get(metric), MEAN_DIGITS[metric]) if block
                         else "not evaluated")
        label = (e.metrics.get("run_info") or {}).get("label")
        row = paper_row(label, metric) if label and is_pascal3d(e) else None
        cells.append(fmt_value(row["mean"], MEAN_DIGITS[metric]) if row else "-")
        table.add(cells)
    return table


def side_by_side_conventions(evaluations: list[Evaluation], metric: str) -> Table | None:
    """Per category: each run that is one of the paper's models in both conventions (where
    evaluated), then the paper's published row (paper's convention)."""
    pairs = []
    for e in evaluations:
        label = (e.metrics.get("run_info") or {}).get("label")
        row = (paper_row(label, metric) if label and is_pascal3d(e) and (e.block("camera") or e.block("paper"))
               else None)
        if row is not None:
            pairs.append((e, row))
    if not pairs:
        return None
    keys = [SHORT_NAMES[c] for c in CLASSES] + ["mean"]
    table = Table(title=f"{metric}: measured here in both conventions beside the paper (measured on real "
                        "Pascal3D+, paper's convention)",
                  header=["model", "source"] + keys,
                  note="The paper's rows are comparable with the paper's-convention rows only.")
    digits = [DIGITS[metric]] * len(CLASSES) + [MEAN_DIGITS[metric]]
    for label in dict.fromkeys(row["model"] for _, row in pairs):
        group = [(e, r) for e, r in pairs if r["model"] == label]
        for e, _ in group:
            for convention in CONVENTIONS:
                block = e.block(convention)
                if not block:
                    continue
                per_class = block.get("per_class") or {}
                ours = [fmt_stat((per_class.get(c) or {}).get(metric), DIGITS[metric]) for c in CLASSES]
                ours.append(fmt_stat((block.get("mean") or {}).get(metric), MEAN_DIGITS[metric]))
                table.add([e.label, f"here, {CONVENTION_LABEL[convention]}"] + ours)
        row = group[0][1]
        table.add([row["model"], f"paper ({row['table']})"] + [fmt_value(row[k], d) for k, d in zip(keys, digits)])
    return table


# --------------------------------------------------------------------------- ablations

def ablation_groups(evaluations: list[Evaluation]) -> list[tuple[str, list[Evaluation]]]:
    """``(factor, evaluations)`` for runs of one model that differ in exactly that factor."""
    infos = []
    for e in evaluations:
        info = e.metrics.get("run_info")
        if info and info.get("model"):
            infos.append((e, info))
    groups = []
    for factor in FACTORS:
        buckets: dict[str, list] = {}
        for e, info in infos:
            rest = {k: v for k, v in (info.get("factors") or {}).items() if k != factor}
            key = json.dumps([info["model"], info.get("convention"), rest], sort_keys=True)
            buckets.setdefault(key, []).append((e, info))
        for members in buckets.values():
            values = {json.dumps((i.get("factors") or {}).get(factor)) for _, i in members}
            if len(members) > 1 and len(values) == len(members):
                groups.append((factor, [e for e, _ in members]))
    return groups


def ablation_table(factor: str, evaluations: list[Evaluation], convention: str, metric: str) -> Table | None:
    model = (evaluations[0].metrics.get("run_info") or {}).get("label") or evaluations[0].name
    rows = [(e, e.block(convention)) for e in evaluations if e.block(convention)]
    if len(rows) < 2:
        return None
    lower = LOWER_IS_BETTER[metric]
    classes = table_classes([e for e, _ in rows])
    table = Table(title=f"Ablation of {factor} for {model}: {metric} ({convention} convention)",
                  header=[factor, "run"] + [short_name(c) for c in classes] + ["mean"],
                  class_columns=(2, 2 + len(classes)))
    cols = [[((b.get("per_class") or {}).get(c) or {}).get(metric) for c in classes]
            + [(b.get("mean") or {}).get(metric)]
            for _, b in rows]
    best = [_best([c[i]["mean"] if c[i] else None for c in cols], lower) for i in range(len(classes) + 1)]
    order = sorted(range(len(rows)), key=lambda i: str((rows[i][0].metrics["run_info"]["factors"] or {}).get(factor)))
    for i in order:
        e, _ = rows[i]
        value = (e.metrics["run_info"].get("factors") or {}).get(factor)
        cells, bold = [str(value), e.name], [False, False]
        for j, stat in enumerate(cols[i]):
            cells.append(fmt_stat(stat, MEAN_DIGITS[metric] if j == len(classes) else DIGITS[metric]))
            bold.append(bool(stat and stat.get("mean") is not None and stat["mean"] == best[j]))
        table.add(cells, bold)
    return table


# --------------------------------------------------------------------------- detections

TOOLBOX_NOTE = ("AP, AP_view, AVP (geodesic < pi/6) and AVS (viewpoint similarity) as the ObjectNet3D toolbox's "
                "VOCevaldetview_validation.m computes them (fractions): every object of the class counts for AP, those "
                "with a viewpoint for the others; the toolbox's rotation is the camera convention's.")


def detection_table(evaluation: Evaluation, convention: str) -> Table | None:
    det = evaluation.metrics.get("detection")
    if not det:
        return None
    block = (det.get("per_convention") or {}).get(convention)
    if not block:
        return None
    classes = class_order(block.get("per_class") or {}, tuple(evaluation.metrics.get("dataset_classes") or CLASSES))
    table = Table(title=f"Detections of {evaluation.label} ({det['format']}, {det['detections']} boxes, IoU >= "
                        f"{det['iou']}; {convention} convention; mean ± std over trials)",
                  header=["metric"] + [short_name(c) for c in classes] + ["mean"],
                  class_columns=(1, 1 + len(classes)),
                  note=TOOLBOX_NOTE if det["format"] == "objectnet3d" else
                  "AP, ARP and AVP as the Pascal3D+ toolkit computes them (fractions); %Detected: the "
                  "ground-truth-box objects a true positive took; %Correct and MedErr (degrees) over those.")
    for name in block.get("metrics", []):
        digits = 1 if name == MEDERR else 3
        cells = [name] + [fmt_stat(block["per_class"][c].get(name), digits) for c in classes]
        cells.append(fmt_stat((block.get("mean") or {}).get(name), digits))
        table.add(cells)
    return table


# --------------------------------------------------------------------------- attribute tables

def quantization_table(floors: dict) -> Table | None:
    """``quantization_floor_deg`` of dictionary.h5 (``{group: {"k", "samples", metric: floor}}``)."""
    if not floors:
        return None
    metrics = sorted({k for v in floors.values() if isinstance(v, dict) for k in v if k not in ("k", "samples")})
    table = Table(title="Quantization floor of the pose dictionaries (median geodesic error of a perfect "
                        "classifier, degrees)", header=["group", "K", "samples"] + metrics,
                  count="not a test set: each dictionary's own training poses (their number: column samples)")
    for group, entry in floors.items():
        if not isinstance(entry, dict):
            entry = {"floor": entry}
        table.add([group, fmt_value(entry.get("k"), 0), fmt_value(entry.get("samples"), 0)]
                  + [fmt_value(entry.get(m), 2) for m in metrics])
    return table


def nested_table(title: str, data: dict) -> Table | None:
    """A table from nested dicts of numbers (e.g. the jitter validation summary): one row per
    leaf dict, named by its path, one column per number."""
    rows: list[tuple[str, dict]] = []

    def walk(node, path):
        if isinstance(node, dict) and node and all(not isinstance(v, dict) for v in node.values()):
            rows.append((path or "all", node))
        elif isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{path} / {k}" if path else str(k))

    walk(data, "")
    if not rows:
        return None
    columns: list[str] = []
    for _, leaf in rows:
        for k, v in leaf.items():
            if k not in columns and (isinstance(v, (int, float)) or v is None):
                columns.append(k)
    table = Table(title=title, header=["group"] + columns)
    for name, leaf in rows:
        cells = [name]
        for c in columns:
            v = leaf.get(c)
            cells.append("-" if v is None else (str(v) if isinstance(v, int) else f"{v:.3f}"))
        table.add(cells)
    return table
