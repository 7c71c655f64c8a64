"""The report stage: its numbers equal metrics.json, ablations, attributes, self-contained HTML."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.pascal3d.layout import CLASSES, SHORT_NAMES
from posepipe.report.tables import paper_results
from posepipe.stages import evaluate as evaluate_stage

from helpers.digests import file_digest
from helpers.evaluate_workdir import FakePredictor, make_workdir, metrics_of
from helpers.figures import text_overlaps
from helpers.markdown import table_rows


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    """A work directory with two runs of mg+ differing only in repr, evaluated in both conventions,
    a loss history, a dictionary.h5 with the quantization floor and a jitter.h5 with validation,
    and its report (built once: the tests below only read it, except the rerun test)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
        workdir = _evaluated(tmp_path_factory.mktemp("report"))
    first = execute_stage("report", workdir)
    assert not first.skipped
    return workdir


def _evaluated(tmp_path):
    workdir = make_workdir(tmp_path, trials=2)
    quat = workdir / "runs" / "fake-quat"
    shutil.copytree(workdir / "runs" / "fake", quat)
    info = json.loads((quat / "run.json").read_text())
    info["repr"] = "quaternion"
    (quat / "run.json").write_text(json.dumps(info))
    # the quaternion run is worse by 3 degrees on every object
    for trial in ("trial-0", "trial-1"):
        data = dict(np.load(quat / trial / "fake.npz"))
        from scipy.spatial.transform import Rotation
        data["rotations"] = data["rotations"] @ Rotation.from_rotvec([0, 0, np.deg2rad(3.0)]).as_matrix()
        np.savez(quat / trial / "fake.npz", **data)
    (workdir / "runs/fake/trial-0/history.json").write_text(json.dumps(
        {"trial": 0, "seed": 1, "epochs": [
            {"epoch": 1, "loss": 2.0, "step_losses": [3.0, 2.0, 1.5], "steps": 3,
             "step_train_errors_deg": [90.0, 60.0, 45.0], "monitor": [{"step": 0, "val": 100.0, "test": 101.0}]},
            {"epoch": 2, "loss": 1.0, "step_losses": [1.2, 1.0, 0.8], "steps": 3,
             "step_train_errors_deg": [30.0, 25.0, 20.0], "monitor": [{"step": 6, "val": 40.0, "test": 42.0}]}]}))
    for run in ("fake", "fake-quat"):
        execute_stage("evaluate", workdir, {"run": run, "convention": "both"})
    with h5py.File(workdir / "dictionary.h5", "w") as fh:
        fh.attrs["quantization_floor_deg"] = json.dumps({"car": {"k": 16, "samples": 100, "euclidean": 7.25}})
    with h5py.File(workdir / "jitter.h5", "w") as fh:
        fh.attrs["size"] = 8
        fh.attrs["validation"] = json.dumps(
            {"overall": {"samples": 10, "keypoint_median_px": 0.25, "iou_median": 0.97}})
        fh["homography"] = np.tile(np.eye(3), (4, 1, 1))
        fh["object"] = np.zeros(4, np.int64)
        fh["patches"] = np.random.default_rng(0).integers(0, 255, (4, 8, 8, 3), dtype=np.uint8)
        fh["offset"] = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 2], [0, 0, 0]], float)
        fh["flip"] = np.array([False, False, False, True])
    return workdir


def cell(stat, digits):
    """The report's ``mean ± std`` cell, written out here (not the package's formatter)."""
    if not stat or stat.get("mean") is None:
        return "-"
    mean = format(stat["mean"], f".{digits}f")
    return mean if stat.get("std") is None else mean + " \u00b1 " + format(stat["std"], f".{digits}f")


def test_report_numbers_equal_metrics_json(evaluated):
    out = evaluated / "report"
    md = (out / "report.md").read_text()
    for convention in ("camera", "paper"):
        for metric, digits, mean_digits in (("MedErr", 1, 2), ("Acc_pi/6", 2, 3)):
            rows = table_rows(md, f"{metric} per category ({convention} convention")
            for run in ("fake", "fake-quat"):
                m = metrics_of(evaluated, run)["metrics"][convention]
                row = rows[f"{run} (M_G+)"]
                for i, cls in enumerate(CLASSES):
                    expected = cell(m["per_class"].get(cls, {}).get(metric), digits)
                    assert row[2 + i] == expected, (convention, metric, run, cls)
                assert row[-1] == cell(m["mean"][metric], mean_digits)
    numbers = json.loads((out / "numbers.json").read_text())
    assert numbers["fake"]["camera"]["per_class"] == metrics_of(evaluated)["metrics"]["camera"]["per_class"]


def test_report_sorting_bold_ablation_and_paper(evaluated):
    md = (evaluated / "report/report.md").read_text()
    lines = [l for l in md[md.index("**MedErr per category (camera"):].splitlines() if l.startswith("| fake")]
    # the better run (fake) comes first in the MedErr table and its mean is bold
    assert lines[0].startswith("| fake (M_G+)") and "**" in lines[0].split("|")[-2]
    ablation = table_rows(md, "Ablation of repr for M_G+: MedErr (camera")
    assert set(ablation) == {"axis-angle", "quaternion"}
    side = table_rows(md, "MedErr: measured here in both conventions")
    paper = next(r for r in paper_results() if r["model"] == "M_G+" and r["metric"] == "MedErr")
    assert side["M_G+"][2:] == [f"{paper[SHORT_NAMES[c]]:.1f}" for c in CLASSES] + [f"{paper['mean']:.2f}"]
    assert "real Pascal3D+" in md
    quant = table_rows(md, "Quantization floor")
    assert quant["car"] == ["car", "16", "100", "7.25"]
    jitter = table_rows(md, "Jitter validation")
    assert jitter["overall"][1:] == ["10", "0.250", "0.970"]
    figures = sorted(p.name for p in (evaluated / "report/figures").iterdir())
    for name in ("bars-mederr-camera.png", "cdf-paper.png", "loss.png", "azimuth-polar.png", "jitter-preview.png",
                 "gallery-car.png", "gallery-bus.png", "errors-by-attribute.png", "near-180.png", "convergence.png"):
        assert name in figures


def test_every_table_carries_its_test_set_and_count(evaluated):
    """Beside every table's title: the test set and its object count for ours, the published
    tables' test objects, and "not a test set" for the dictionaries' and the jitter's."""
    from posepipe.report.tables import PAPER_COUNT, PUBLISHED_COUNT

    md = (evaluated / "report/report.md").read_text()
    lines = md.splitlines()
    tables = [i for i, line in enumerate(lines) if line.startswith("**")]
    assert all(lines[i + 2].startswith("| ") or lines[i + 3].startswith("| ") for i in tables)  # titles of tables
    others = {"**Paper": f"_{PAPER_COUNT}_", "**Published": f"_{PUBLISHED_COUNT}_",
              "**Quantization": "_not a test set: each dictionary's own training poses (their number: column "
                                "samples)_",
              "**Jitter": "_not a test set: jittered training samples against their re-renders_"}
    ours = [i for i in tables if not lines[i].startswith(tuple(others))]
    assert len(ours) >= 12  # ranking, orderings, conventions, per category, ablations, near-180 shares
    for i in tables:
        expected = next((line for start, line in others.items() if lines[i].startswith(start)),
                        "_test set voc12val-easy: 5 objects_")
        assert lines[i].endswith("  ") and lines[i + 1] == expected, lines[i]
    assert {start for start in others if any(lines[i].startswith(start) for i in tables)} == set(others)
    html = (evaluated / "report/index.html").read_text()
    assert html.count('<span class="count">test set voc12val-easy: 5 objects</span>') == len(ours)
    assert html.count('<span class="count">') == len(tables)


def test_report_of_another_test_set_reads_its_folder_and_says_so(evaluated, tmp_path):
    workdir = tmp_path / "work"
    shutil.copytree(evaluated, workdir)
    with pytest.raises(InputError, match="no evaluations of split 'test', test set posecontrast"):
        execute_stage("report", workdir, {"test_set": "posecontrast"})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
        execute_stage("evaluate", workdir, {"run": "fake", "error": "spectral-norm"})
    result = execute_stage("report", workdir, {"error": "spectral-norm", "gallery": False, "jitter_preview": 0})
    md = (result.output / "report.md").read_text()
    assert "_test set voc12val-easy: 5 objects; spectral-norm evaluator" in md
    assert "fake-quat" not in md  # only the evaluation of that folder


def test_convergence_points_count_steps_across_epochs(evaluated):
    from posepipe.report.readers import convergence as _convergence

    c = _convergence(evaluated / "runs/fake/trial-0/history.json")
    assert c["train"] == [(1, 90.0), (2, 60.0), (3, 45.0), (4, 30.0), (5, 25.0), (6, 20.0)]
    assert c["held_out"] == {"val": [(0, 100.0), (6, 40.0)], "test": [(0, 101.0), (6, 42.0)]}


def test_html_is_self_contained(evaluated):
    page = (evaluated / "report/index.html").read_text()
    assert page.count('src="data:image/png;base64,') == len(list((evaluated / "report/figures").iterdir()))
    assert not re.search(r'(src|href)="(?!data:)', page)
    assert "http://" not in page and "https://" not in page
    assert "<table>" in page and "<b>" in page


def test_rerun_does_nothing_and_naming_runs(evaluated, tmp_path):
    assert execute_stage("report", evaluated).skipped
    # naming the runs reports only those (into a copy: the other tests read the full report)
    copy = tmp_path / "copy"
    shutil.copytree(evaluated, copy)
    only = execute_stage("report", copy, {"runs": ["fake"]})
    assert not only.skipped
    assert "fake-quat" not in (copy / "report/report.md").read_text()


def test_same_inputs_same_bytes(tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate_stage, "PREDICTOR_LOADER", FakePredictor)
    digests = []
    for sub in ("a", "b"):
        workdir = make_workdir(tmp_path / sub, trials=2)
        execute_stage("evaluate", workdir, {"run": "fake"})
        execute_stage("report", workdir)
        digests.append(sorted((p.name, file_digest(p))
                              for p in (workdir / "report").rglob("*") if p.is_file()
                              and p.name != "posepipe-stage.json"))
    assert digests[0] == digests[1]


def test_bad_input(tmp_path):
    workdir = tmp_path / "empty"
    workdir.mkdir()
    with pytest.raises(InputError, match="no evaluations"):
        execute_stage("report", workdir)
    with pytest.raises(InputError, match="not found"):
        execute_stage("report", workdir, {"runs": ["missing"]})


def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


# Measures the page after it loaded: every figure's and table's box (CSS pixels, page
# coordinates) and whether each image decoded; written into the title (changes no layout).
PROBE = """<script>
window.addEventListener("load", () => {
  const box = e => { const r = e.getBoundingClientRect();
                     return [r.left + scrollX, r.top + scrollY, r.width, r.height]; };
  document.title = "PROBE" + JSON.stringify({
    height: document.documentElement.scrollHeight,
    images: [...document.images].map(i => ({box: box(i), decoded: i.complete && i.naturalWidth > 0})),
    tables: [...document.querySelectorAll("table")].map(t => ({box: box(t), rows: t.rows.length}))});
});
</script>"""


def _chromium(page: Path, *args: str, height: int = 1600) -> subprocess.CompletedProcess:
    cmd = [_browser(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           "--force-device-scale-factor=1", "--virtual-time-budget=10000", f"--window-size=1200,{height}",
           *args, page.absolute().as_uri()]
    return subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=600)  # a hang guard only


@pytest.mark.skipif(_browser() is None, reason="no headless Chromium installed")
def test_html_renders_in_headless_chromium(evaluated, tmp_path):
    """What a reader sees: every figure decoded and drawn (a varied region where its <img> is),
    every table laid out with its rows and text."""
    import cv2

    page = tmp_path / "index.html"
    source = (evaluated / "report/index.html").read_text()
    page.write_text(source.replace("</body>", PROBE + "</body>"))
    dom = _chromium(page, "--dump-dom").stdout
    probe = json.loads(html_unescape(re.search(r"<title>PROBE(.*?)</title>", dom, re.S).group(1)))
    assert len(probe["images"]) == source.count("<img") == len(list((evaluated / "report/figures").iterdir()))
    assert len(probe["tables"]) == source.count("<table>") >= 5
    shot = tmp_path / "shot.png"
    _chromium(page, f"--screenshot={shot}", height=int(probe["height"]) + 10)
    image = cv2.imread(str(shot), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape[0] >= probe["height"]

    def region(box):
        x, y, w, h = (int(round(v)) for v in box)
        assert w > 50 and h > 20, box
        return image[y + 2:y + h - 2, x + 2:x + w - 2]  # inside the border

    for figure in probe["images"]:
        assert figure["decoded"], figure
        pixels = region(figure["box"])
        # drawn: not one flat colour; lines, bars, text and points make dark and varied pixels
        assert pixels.std() > 10 and (pixels < 128).mean() > 0.002, figure
    for table in probe["tables"]:
        assert table["rows"] >= 2, table
        pixels = region(table["box"])
        assert pixels.std() > 10 and (pixels < 128).mean() > 0.005, table


def html_unescape(text: str) -> str:
    import html

    return html.unescape(text)


def test_figure_labels_do_not_overlap(evaluated, tmp_path, monkeypatch):
    """Every figure the report makes, drawn in-process: no text of one axes lies on another's."""
    from posepipe.report import figures as report_figures

    checked, overlaps = [], {}
    png = report_figures._png

    def check_then_png(fig, dpi):
        name = fig.texts[0].get_text() if fig.texts else fig.axes[0].get_title()
        checked.append(name)
        found = text_overlaps(fig)
        if found:
            overlaps[name] = found
        return png(fig, dpi)

    monkeypatch.setattr(report_figures, "_png", check_then_png)
    copy = tmp_path / "copy"
    shutil.copytree(evaluated, copy)
    execute_stage("report", copy, force=True)
    assert len(checked) == len(list((copy / "report/figures").iterdir())) >= 5
    assert not overlaps, overlaps


def test_report_ranks_models_with_paired_standard_errors(evaluated):
    """fake-quat's rotations are 3 degrees off fake's on every object: the ranking puts fake
    first, with the paired standard error of the difference (same objects, same draws) well
    under what the two standard errors give unpaired."""
    md = (evaluated / "report/report.md").read_text()
    rows = table_rows(md, "Ranking by MedErr (camera convention")
    assert [r[1] for r in sorted(rows.values(), key=lambda r: int(r[0]))] == ["fake (M_G+)", "fake-quat (M_G+)"]
    ranking = json.loads((evaluated / "report/ranking.json").read_text())["ranking"]
    first, second = ranking["camera"]
    mederr = {run: metrics_of(evaluated, run)["metrics"]["camera"]["mean"]["MedErr"]["mean"]
              for run in ("fake", "fake-quat")}
    assert first["MedErr"] == mederr["fake"] and second["MedErr"] == mederr["fake-quat"]
    step = first["next"]
    assert step["paired"] and step["clear"]
    assert step["difference"] == pytest.approx(mederr["fake-quat"] - mederr["fake"])
    assert step["standard_error"] < 0.5 * np.hypot(first["standard_error"], second["standard_error"])
    assert step["clear"] == (step["difference"] > 2 * step["standard_error"])
    sign = "<" if step["clear"] else "\u2248"
    assert rows["1"][-1] == ("yes" if step["clear"] else "no") and f"fake (M_G+) {sign} fake-quat (M_G+)" in md


def test_report_tests_the_papers_orderings_its_runs_allow(evaluated):
    """The fixture's runs are one mg+ in two representations: the one claim they can test."""
    claims = json.loads((evaluated / "report/ranking.json").read_text())["paper_orderings"]["camera"]
    assert [(c["claim"], c["better"], c["worse"]) for c in claims] == [
        ("axis-angle beats quaternion", "fake (M_G+)", "fake-quat (M_G+)")]
    md = (evaluated / "report/report.md").read_text()
    assert "The paper's orderings on these runs (camera convention)" in md


def test_convergence_marks_where_the_warmup_phase_ends(tmp_path, monkeypatch):
    """A run that trains ms+ and then mg+ (two epochs) has its phases in the convergence data and
    a dotted line at the first mg+ step, with both models' names in the panel; a one-phase run
    has neither."""
    import json as _json

    from posepipe.report import figures as report_figures
    from posepipe.report.readers import convergence as _convergence

    def history(path, models):
        path.write_text(_json.dumps({"epochs": [{"model": m, "steps": 3, "step_train_errors_deg": [50.0, 40.0, 30.0]}
                                                for m in models]}))
        return _convergence(path)

    warm = history(tmp_path / "warm.json", ["ms+", "mg+"])
    plain = history(tmp_path / "plain.json", ["rg"])
    assert warm["phases"] == [(0, "ms+"), (3, "mg+")] and plain["phases"] == [(0, "rg")]
    drawn = []
    png = report_figures._png
    monkeypatch.setattr(report_figures, "_png", lambda fig, dpi: (drawn.append(fig), png(fig, dpi))[1])
    assert report_figures.convergence_curves([("mg+", warm), ("rg", plain)])
    warm_ax, plain_ax = drawn[0].axes[:2]
    dotted = [line for line in warm_ax.get_lines() if line.get_linestyle() == ":"]
    assert len(dotted) == 1 and list(dotted[0].get_xdata()) == [3, 3]
    assert {t.get_text().strip() for t in warm_ax.texts} == {"ms+", "mg+"}
    assert not [line for line in plain_ax.get_lines() if line.get_linestyle() == ":"] and not plain_ax.texts
