"""posepipe.report.tables: category table cells, the ranking's standard errors, the paper's orderings,
and the paper's numbers against the shared copy."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from posepipe.pascal3d.layout import CLASSES, SHORT_NAMES
from posepipe.report.tables import paper_results


def test_category_table_cells_written_by_hand():
    from posepipe.report.tables import Evaluation, category_table

    per_class = {"aeroplane": {"MedErr": {"mean": 12.34, "std": 0.56}, "Acc_pi/6": {"mean": 0.8125, "std": 0.0}},
                 "bus": {"MedErr": {"mean": 7.0, "std": None}}}
    block = {"per_class": per_class, "mean": {"MedErr": {"mean": 9.6666, "std": 1.25}}}
    a = Evaluation("a", Path("."), {"trials": 2, "metrics": {"camera": block}})
    b = Evaluation("b", Path("."), {"trials": 1, "metrics": {"camera": {"per_class": {}, "mean": {}}}})
    table = category_table([b, a], "camera", "MedErr")
    assert table.header[:4] == ["model", "trials", "aero", "bike"] and table.header[-1] == "mean"
    row = dict(zip(table.header, table.rows[0]))
    assert table.rows[0][0] == "a" and row["trials"] == "2"
    assert row["aero"] == "12.3 \u00b1 0.6" and row["bus"] == "7.0" and row["car"] == "-"
    assert row["mean"] == "9.67 \u00b1 1.25"
    assert table.rows[1][0] == "b" and table.rows[1][2:] == ["-"] * 13
    acc = dict(zip(table.header, category_table([a], "camera", "Acc_pi/6").rows[0]))
    assert acc["aero"] == "0.81 \u00b1 0.00" and acc["mean"] == "-"


def test_paper_results_equal_the_shared_copy(shared_dir):
    path = shared_dir / "paper" / "pascal3d_results.csv"
    if not path.exists():
        pytest.skip("../shared/paper is absent")
    with open(path, newline="") as fh:
        shared = list(csv.DictReader(fh))
    ours = paper_results()
    assert len(ours) == len(shared)
    for a, b in zip(ours, shared):
        assert (a["table"], a["metric"], a["model"]) == (b["table"], b["metric"], b["model"])
        for key in [SHORT_NAMES[c] for c in CLASSES] + ["mean"]:
            assert a[key] == float(b[key])


def test_ranking_standard_errors_are_the_metrics_conventions():
    """Each model's bootstrap is computed once and shared by its comparisons: every standard
    error of the ranking is still posepipe.evaluation.metrics' own, paired (mederr_difference)
    for models on the same objects, the two in quadrature otherwise."""
    from posepipe.evaluation.metrics import mederr_difference, mederr_standard_error
    from posepipe.report.tables import RankedModel, ranking

    rng = np.random.default_rng(3)
    classes = np.repeat(["car", "bus", "chair"], [30, 20, 25])
    objects = np.arange(len(classes))

    def model(label, errors, classes=classes, objects=objects):
        return RankedModel(label=label, errors=errors, classes=classes, objects=objects, acc=None,
                           mederr=float(np.mean([np.median(errors[:, classes == c]) for c in set(classes)])))

    same = [model(f"m{i}", rng.gamma(2.0, 8.0 + 3 * i, (3, len(classes)))) for i in range(3)]
    other_classes = np.repeat(["car", "bus"], 25)
    other = model("other", rng.gamma(2.0, 30.0, (1, 50)), other_classes, np.arange(50))
    rows = {r["label"]: r for r in ranking(same + [other])}
    by_label = {m.label: m for m in same + [other]}
    for label, row in rows.items():
        m = by_label[label]
        assert row["standard_error"] == mederr_standard_error(m.errors, m.classes)
        if "next" not in row:
            continue
        n = by_label[row["next"]["label"]]
        if n is other or m is other:
            assert not row["next"]["paired"]
            assert row["next"]["standard_error"] == pytest.approx(
                np.hypot(mederr_standard_error(m.errors, m.classes), mederr_standard_error(n.errors, n.classes)))
        else:
            assert row["next"]["paired"]
            assert (row["next"]["difference"], row["next"]["standard_error"]) == mederr_difference(
                m.errors, n.errors, m.classes)


def test_paper_orderings_pair_runs_that_differ_in_the_model_only():
    """Unit test of the claims table on constructed errors: rg is 2 degrees better than re on
    every object (a clear step), mg and rg level (noise of 2 degrees an object); the 300-step mg has
    no 300-step partner; two 1,200-step c runs make "mg against c" ambiguous, so it is left out."""
    from posepipe.report.tables import RankedModel, paper_claims

    rng = np.random.default_rng(0)
    classes = np.repeat(["car", "bus"], 40)
    objects = np.arange(80)
    base = rng.gamma(2.0, 8.0, 80)

    def run(label, model, errors, steps=1200, repr_="axis-angle"):
        errors = np.atleast_2d(errors)
        mederr = float(np.mean([np.median(errors[0][classes == c]) for c in ("bus", "car")]))
        return RankedModel(label=label, errors=errors, classes=classes, objects=objects, mederr=mederr, acc=None,
                           model=model, factors={"repr": repr_, "backbone": "small_flat", "data": "both"},
                           steps=steps)

    models = [run("re", "re", base + 2.0), run("rg", "rg", base), run("mg-300", "mg", base, steps=300),
              run("mg", "mg", base + rng.normal(0.0, 2.0, 80)), run("c-a", "c", base), run("c-b", "c", base + 1.0),
              run("rg-q", "rg", base + 5.0, repr_="quaternion"), run("c-q", "c", base, repr_="quaternion")]
    rows = {(r["better"], r["worse"]): r for r in paper_claims(models)}
    assert set(rows) == {("rg", "re"), ("mg", "rg"), ("rg", "rg-q")}  # not c against c-q: two axis-angle c runs
    step = rows[("rg", "re")]
    assert step["difference"] == pytest.approx(2.0) and step["paired"] and step["clear"] and step["steps"] == 1200
    assert rows[("rg", "rg-q")]["claim"] == "axis-angle beats quaternion" and rows[("rg", "rg-q")]["clear"]
    level = rows[("mg", "rg")]
    assert not level["clear"] and not level["clearly_reversed"] and level["standard_error"] > 0.1


def test_runs_of_other_widths_are_no_pair_of_a_claim_but_an_ablation_of_width():
    """A claim pairs runs of the same network width only; two runs of one model that differ in
    the width alone are an ablation of it."""
    from posepipe.report.tables import RankedModel, ablation_groups, paper_claims

    classes = np.repeat(["car", "bus"], 20)
    objects = np.arange(40)
    base = np.random.default_rng(2).gamma(2.0, 8.0, 40)

    def run(label, model, errors, width):
        mederr = float(np.mean([np.median(errors[classes == c]) for c in ("bus", "car")]))
        return RankedModel(label=label, errors=np.atleast_2d(errors), classes=classes, objects=objects,
                           mederr=mederr, acc=None, model=model, steps=100,
                           factors={"repr": "axis-angle", "backbone": "small_flat", "width": width, "data": "both"})

    rows = paper_claims([run("mg+-16", "mg+", base, 16), run("mg-32", "mg", base + 1.0, 0)])
    assert rows == []
    rows = paper_claims([run("mg+-16", "mg+", base, 16), run("mg-16", "mg", base + 1.0, 16)])
    assert [(r["better"], r["worse"]) for r in rows] == [("mg+-16", "mg-16")]

    class Evaluated:  # what ablation_groups reads of an evaluation: its metrics' run_info
        def __init__(self, width):
            self.metrics = {"run_info": {"model": "mg+", "convention": "camera",
                                         "factors": {"repr": "axis-angle", "backbone": "small_flat",
                                                     "width": width, "data": "both"}}}

    narrow, own = Evaluated(16), Evaluated(0)
    assert ablation_groups([narrow, own]) == [("width", [narrow, own])]


def _paper_mean_mederr() -> dict[str, float]:
    """{label: mean MedErr} of the paper's tables, read from the packaged CSV with the csv module
    (the first row of a label, as printed: every table that repeats a label repeats its value)."""
    text = (Path(__file__).resolve().parents[2] / "pipeline/posepipe/data/paper_results.csv").read_text()
    rows = csv.DictReader(line for line in text.splitlines() if not line.startswith("#"))
    means: dict[str, float] = {}
    for row in rows:
        if row["metric"] == "MedErr":
            means.setdefault(row["model"], float(row["mean"]))
    return means


def test_every_ordering_called_the_papers_holds_in_the_papers_own_table():
    """Each claim of PAPER_CLAIMS, and "axis-angle beats quaternion" for each model it is tested
    for, has the better model's mean MedErr below the worse one's in the paper's tables; the pairs
    the tables reverse or lack are not claimed (M_G against C, M_X+ without M_X, R_E and M_G
    against their quaternion twins)."""
    from posepipe.io.runs import PAPER_LABELS
    from posepipe.report.tables import AXIS_ANGLE_CLAIM_MODELS, PAPER_CLAIMS, paper_mederr

    means = _paper_mean_mederr()
    for claim, better, worse in PAPER_CLAIMS:
        b, w = PAPER_LABELS[better], PAPER_LABELS[worse]
        assert b in means and w in means, (claim, better, worse)
        assert means[b] < means[w], (claim, better, worse)
        assert (paper_mederr(better), paper_mederr(worse)) == (means[b], means[w])
    for model in AXIS_ANGLE_CLAIM_MODELS:
        label = PAPER_LABELS[model]
        assert means[f"{label} / Axis-angle"] < means[f"{label} / Quaternion"], model
        assert paper_mederr(model, "quaternion") == means[f"{label} / Quaternion"]
    pairs = {(better, worse) for _, better, worse in PAPER_CLAIMS}
    assert ("mg", "c") not in pairs and ("mx+", "mx") not in pairs
    assert means["C"] < means["M_G"] and "M_X" not in means  # why: the paper's own numbers
    for model in ("re", "mg"):
        label = PAPER_LABELS[model]
        assert model not in AXIS_ANGLE_CLAIM_MODELS
        assert means[f"{label} / Quaternion"] < means[f"{label} / Axis-angle"]


def test_a_claim_row_carries_the_papers_mederr_beside_ours():
    """The claims table shows the paper's MedErr of each pair (its tables' means) beside the runs'
    own; an axis-angle claim the paper's representation table does not make (R_E's) is left out."""
    from posepipe.report.tables import RankedModel, paper_claims, paper_claims_table

    classes = np.repeat(["car", "bus"], 20)
    objects = np.arange(40)
    base = np.random.default_rng(1).gamma(2.0, 8.0, 40)

    def run(label, model, errors, repr_="axis-angle"):
        mederr = float(np.mean([np.median(errors[classes == c]) for c in ("bus", "car")]))
        return RankedModel(label=label, errors=np.atleast_2d(errors), classes=classes, objects=objects,
                           mederr=mederr, acc=None, model=model,
                           factors={"repr": repr_, "backbone": "small_flat", "data": "both"}, steps=100)

    models = [run("mg+", "mg+", base), run("mg", "mg", base + 1.0), run("c", "c", base + 0.5),
              run("mg+-q", "mg+", base + 2.0, "quaternion"), run("re", "re", base + 9.0),
              run("re-q", "re", base + 8.0, "quaternion")]
    rows = {(r["better"], r["worse"]): r for r in paper_claims(models)}
    assert set(rows) == {("mg+", "mg"), ("mg+", "c"), ("mg+", "mg+-q")}
    assert (rows[("mg+", "mg")]["paper_better_MedErr"], rows[("mg+", "mg")]["paper_worse_MedErr"]) == (10.10, 11.44)
    assert (rows[("mg+", "mg+-q")]["paper_better_MedErr"], rows[("mg+", "mg+-q")]["paper_worse_MedErr"]) == \
        (10.10, 10.75)
    table = paper_claims_table(list(rows.values()), "camera")
    assert table.header[1] == "the paper's MedErr"
    assert any(cells[0] == "one Delta per bin beats one Delta" and cells[1] == "10.10 / 11.44" for cells in table.rows)


# --------------------------------------------------------------------------- published numbers and their evaluators

KEYS = [SHORT_NAMES[c] for c in CLASSES]


def test_every_published_number_has_its_source_evaluator_and_test_objects():
    from posepipe.report.tables import published_results

    rows = published_results() + paper_results()
    assert len(rows) == 100  # 16 later-method rows and the paper's 84
    for r in rows:
        name = r.get("method") or r["model"]
        assert r["evaluator"] in ("geodesic", "spectral-norm", "unknown"), name
        assert r["evaluator_source"].strip(), name
        assert r["mean"] is not None, name
        if "method" in r:  # the later methods: where each number and its objects come from
            assert r["source"].strip() and r["test_set"].strip() and r["mean_over"] in ("classes", "objects"), name
            per_class = [r[k] for k in KEYS]
            assert all(v is None for v in per_class) or all(v is not None for v in per_class), name
            if per_class[0] is not None and r["mean_over"] == "classes":  # typed as published: the mean agrees
                assert np.mean(per_class) == pytest.approx(r["mean"], abs=0.006 if r["metric"] == "MedErr" else 6e-5)


def test_the_spectral_norm_numbers_are_marked():
    """Render-for-CNN, deep directional statistics and the first spherical-regression numbers
    came from the spectral-norm evaluator; the corrected ones and the others did not."""
    from posepipe.report.tables import published_results

    evaluator = {r.get("method") or r["model"]: r["evaluator"] for r in published_results() + paper_results()}
    spectral = {name for name, e in evaluator.items() if e == "spectral-norm"}
    assert spectral == {"Su2015 (Render4CNN)", "Su2015 (Render-for-CNN; released model)",
                        "Prokudin2018 (deep directional statistics)", "Liao2019 (spherical regression; first numbers)",
                        "Penedones2012 (reimplemented by Liao2019; first numbers)"}
    assert evaluator["Liao2019 (spherical regression; corrected)"] == "geodesic"
    assert evaluator["Tulsiani2015 (V&K)"] == evaluator["M_G+"] == evaluator["Zhou2018 (StarMap)"] == "geodesic"


def test_spectral_rows_are_marked_never_bold_and_followed_by_their_geodesic_median():
    from posepipe.report.tables import IMPLIED, SPECTRAL_MARK, paper_table, published_table

    table = paper_table("state-of-the-art", "MedErr")
    names = [row[0] for row in table.rows]
    su = names.index("Su2015 (Render4CNN) " + SPECTRAL_MARK)
    assert names[su + 1] == f"Su2015 (Render4CNN) {IMPLIED}" and table.rows[su][-1] == "spectral-norm"
    assert table.rows[su + 1][-2] == f"{11.68 * np.sqrt(2):.2f}" and not any(table.bold[su])
    assert "sqrt(2) too small" in table.note
    acc = paper_table("state-of-the-art", "Acc_pi/6")
    assert not any(IMPLIED in row[0] for row in acc.rows)  # an accuracy at 42.4 degrees cannot be corrected
    later = published_table("MedErr")
    assert later is not None and "Sources: " in later.note and "Note.md" in later.note
    starmap = next(row for row in later.rows if row[0] == "Zhou2018 (StarMap)")
    assert starmap[13] == "10.38 (over objects)"


@pytest.mark.parametrize("method, counts", [
    # spherical regression's corrected test set: the easy objects with coarse viewpoints, 2136
    ("Liao2019 (spherical regression; corrected)", [276, 118, 244, 252, 154, 310, 247, 23, 137, 40, 113, 222]),
    # StarMap's: the 2113 objects of the easy list (its mean is over those objects)
    ("Zhou2018 (StarMap)", [275, 118, 232, 251, 154, 308, 244, 21, 136, 39, 113, 222]),
    # Render-for-CNN's released model: 2108 (bottle 248, motorbike 134)
    ("Su2015 (Render-for-CNN; released model)", [275, 118, 232, 248, 154, 308, 244, 21, 134, 39, 113, 222]),
])
def test_published_accuracies_imply_the_documented_object_counts(method, counts):
    """Each published per-class accuracy is a whole number of correct objects over the count the
    data file (and docs/evaluate.md) gives for its test set."""
    from posepipe.report.tables import published_results

    row = next(r for r in published_results() if r["method"] == method and r["metric"] == "Acc_pi/6")
    places = max(len(f"{row[k]}".split(".")[1]) for k in KEYS)
    for key, n in zip(KEYS, counts):
        assert round(round(row[key] * n) / n, places) == pytest.approx(row[key], abs=10 ** -places / 2), key
    if row["mean_over"] == "objects":
        assert sum(row[k] * n for k, n in zip(KEYS, counts)) / sum(counts) == pytest.approx(row["mean"], abs=1e-4)


def _objectnet3d_evaluation(name: str, classes: list[str], dataset_classes: list[str]):
    from posepipe.report.tables import Evaluation

    per_class = {c: {"MedErr": {"mean": 10.0 + i, "std": None}} for i, c in enumerate(classes)}
    block = {"per_class": per_class, "mean": {"MedErr": {"mean": 20.0, "std": None}}}
    return Evaluation(name, Path("."), {"trials": 1, "metrics": {"camera": block}, "dataset": "objectnet3d",
                                        "dataset_classes": dataset_classes})


def test_category_table_of_another_data_set_has_its_classes_as_columns():
    """Columns from the runs' classes in their data set's order (not Pascal3D+'s 12), short names
    falling back to the class name; the paper's published column is not set beside them."""
    from posepipe.report.tables import category_table, conventions_table, table_classes

    listed = ["bottle", "can", "car", "chair", "cup", "diningtable"]
    e = _objectnet3d_evaluation("a", ["cup", "can", "diningtable"], listed)
    assert table_classes([e]) == ["can", "cup", "diningtable"]
    table = category_table([e], "camera", "MedErr")
    assert table.header == ["model", "trials", "can", "cup", "dtable", "mean"]
    assert dict(zip(table.header, table.rows[0]))["can"] == "11.0"
    conventions = conventions_table([e], "MedErr")
    assert conventions.rows[0][-1] == "-"


def test_a_table_of_many_classes_is_split_into_parts_of_twelve():
    from posepipe.report.tables import category_table, split_table

    classes = [f"class{i:03d}" for i in range(30)]
    table = category_table([_objectnet3d_evaluation("a", classes, classes)], "camera", "MedErr")
    parts = split_table(table)
    assert [len(p.header) for p in parts] == [2 + 12, 2 + 12, 2 + 6 + 1]
    assert [p.header[2] for p in parts] == ["class000", "class012", "class024"] and parts[-1].header[-1] == "mean"
    assert parts[0].title.endswith("(classes 1-12 of 30)") and parts[2].title.endswith("(classes 25-30 of 30)")
    assert parts[1].rows[0][:3] == ["a", "1", "22.0"] and parts[2].rows[0][-1] == "20.00"
    assert len(split_table(category_table([_objectnet3d_evaluation("b", classes[:12], classes)], "camera",
                                          "MedErr"))) == 1
