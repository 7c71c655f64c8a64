"""`posepipe train MODEL` as typed, for every model: the pose dictionary it needs is made first.

One tiny work directory (3 classes, 210 rendered poses, so that K = 200 fits) after the default
chain's data stages (synth, prepare, crop, jitter; no `posepipe dictionary`); each model trains
for one step of its own loss (and one of its warm-up loss) through the CLI with no --k and no
--dictionary. The dictionaries accumulate in the module's work directory: the first model of a
dictionary makes it, the others find it up to date. The expected files are the spec of
docs/train.md ("Pose dictionaries"), written out here.
"""

import re
import shutil
from pathlib import Path

import pytest
import torch

from posepipe.names import MODELS

from helpers.small_chain import assert_one_error_line, cli

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

CLASSES = "car,chair,bus"
DATA = [("synth", "pascal3d", "--per-class", "8", "--classes", CLASSES, "--seed", "0"),
        ("synth", "renderforcnn", "--per-class", "70", "--classes", CLASSES, "--seed", "0"),
        ("prepare", "pascal3d"), ("prepare", "renderforcnn", "--size", "32"), ("crop", "--size", "32"),
        ("jitter", "--size", "32", "--materialize")]
TINY = ["--backbone", "small", "--image-size", "16", "--steps-per-epoch", "1", "--epochs", "1", "--device", "cpu",
        "--workers", "0", "--threads", "1"]
K16, K100, K200 = "dictionaries/axis-angle-k16.h5", "dictionaries/axis-angle-k100.h5", "dictionary.h5"
# the file each model reads: its K (the paper's), its soft labels' gamma (mxp, mxp+: 10; mx, mx+: the
# paper's rule, the dictionary stage's default), axis-angle, camera convention, shared by all classes
EXPECTED = {"re": None, "rg": None, "c": K200, "ms": K100, "ms+": K16, "mg": K200, "mg+": K16, "mr": K200,
            "mr+": K16, "mp": K200, "mp+": K16, "mx": K16, "mx+": K16, "mxp": "dictionaries/axis-angle-k100-gamma10.h5",
            "mxp+": "dictionaries/axis-angle-k16-gamma10.h5", "mle": K100, "mle+": K16}
KEY_POSES = {K16: 16, K100: 100, K200: 200, EXPECTED["mxp"]: 100, EXPECTED["mxp+"]: 16}


@pytest.fixture(scope="module")
def data_workdir(tmp_path_factory) -> Path:
    """The default chain's data stages, no dictionary."""
    workdir = tmp_path_factory.mktemp("as-typed") / "work"
    for args in DATA:
        result = cli(workdir, *args)
        assert result.exit_code == 0, result.output
    return workdir


@pytest.fixture(scope="module")
def workdir(data_workdir, tmp_path_factory) -> Path:
    """A copy of the data in which every model of the module trains (its dictionaries accumulate)."""
    copy = tmp_path_factory.mktemp("models") / "work"
    shutil.copytree(data_workdir, copy)
    return copy


def test_the_expected_files_cover_every_model():
    assert set(EXPECTED) == set(MODELS)


@pytest.mark.parametrize("model", MODELS)
def test_train_model_as_typed_makes_and_reads_the_dictionary_it_needs(workdir, model):
    shown = cli(workdir, "train", model, *TINY, "--show-manifest")
    assert shown.exit_code == 0, shown.output
    line = next(x for x in shown.output.splitlines() if x.startswith("pose dictionary:"))
    expected = EXPECTED[model]
    assert (expected or "none") in line, line
    result = cli(workdir, "train", model, *TINY)
    assert result.exit_code == 0, result.output
    run = Path(result.output.strip().splitlines()[-1])
    assert run == workdir.absolute() / "runs" / f"{model}-axis-angle"
    state = torch.load(run / "trial-0" / "model.pt", map_location="cpu", weights_only=False)
    if expected is None:
        assert state["config"]["k"] == 0
        return
    assert (workdir / expected).is_file()
    assert state["config"]["k"] == KEY_POSES[expected]
    status = cli(workdir, "status")
    row = next(x for x in status.output.splitlines() if x.startswith("dictionary") and f" {expected} " in x)
    assert "up to date" in row and f"`posepipe train {model}`" in row, status.output


def test_a_dictionary_of_the_model_is_made_once_and_a_changed_input_makes_it_again(workdir):
    first = cli(workdir, "train", "ms+", *TINY, "--name", "again")
    assert first.exit_code == 0, first.output
    assert "dictionary dictionaries/axis-angle-k16.h5 (for train ms+): done" not in first.output  # made before
    made = (workdir / K16).stat().st_mtime_ns
    shutil.copyfile(workdir / "jitter.h5", workdir / "jitter-copy.h5")
    try:
        with open(workdir / "jitter.h5", "ab") as fh:  # the labelled file changes: the dictionary is stale
            fh.write(b"\0")
        status = cli(workdir, "status")
        row = next(x for x in status.output.splitlines() if f" {K16} " in x and "for `posepipe train" in x)
        assert "stale" in row and "changed input file jitter" in row, row
    finally:
        shutil.move(workdir / "jitter-copy.h5", workdir / "jitter.h5")
    assert (workdir / K16).stat().st_mtime_ns == made


def test_a_dictionary_file_given_is_read_as_it_is(data_workdir, tmp_path):
    workdir = tmp_path / "work"
    shutil.copytree(data_workdir, workdir)
    made = cli(workdir, "dictionary", "--k", "16", "--output", "mine.h5")
    assert made.exit_code == 0, made.output
    result = cli(workdir, "train", "mg+", *TINY, "--dictionary", "mine.h5")
    assert result.exit_code == 0, result.output
    assert not (workdir / "dictionaries").exists()
    shown = cli(workdir, "train", "mg+", *TINY, "--dictionary", "mine.h5", "--show-manifest")
    assert "pose dictionary: mine.h5 (data.dictionary, read as it is)" in shown.output


def test_a_dictionary_that_cannot_be_made_is_one_line_naming_what_is_missing(data_workdir, tmp_path):
    workdir = tmp_path / "work"
    shutil.copytree(data_workdir, workdir)
    too_many = cli(workdir, "train", "mg+", *TINY, "--k", "500")
    line = assert_one_error_line(too_many, "dictionaries/axis-angle-k500.h5", "fewer than K = 500", "train mg+")
    counted = re.search(r"(\d+) distinct training poses in rendered\.h5, fewer than K = 500", line)
    assert counted and 0 < int(counted.group(1)) < 500, line
    (workdir / "rendered.h5").unlink()
    missing = cli(workdir, "train", "mx", *TINY)
    assert_one_error_line(missing, workdir.absolute() / "rendered.h5", "cannot make the pose dictionary", K16,
                          "input 'rendered' not found", "posepipe prepare renderforcnn")
