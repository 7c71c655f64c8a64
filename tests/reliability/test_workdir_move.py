"""A work directory copied or moved together with its dataset keeps working.

``annotations.h5`` (and ``rendered.h5``, ``crops.h5``) store a dataset root that lies inside the
work directory relative to it (``data/pascal3d``), so a copy reads its own copy of the images,
nothing reruns, and a forced rerun writes the bytes of the original. A root outside the work
directory stays absolute; once it is gone, every stage that reads it says so in one line naming
it and the flag that records a new one.
"""

from __future__ import annotations

import shutil

import cv2
import h5py
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage, plan_stage

from helpers.digests import output_digests, tree_digests
from helpers.small_chain import VALUES, assert_one_error_line, cli, cli_args, quiet_runner

STEPS = ["synth-pascal3d", "prepare-pascal3d", "synth-renderforcnn", "prepare-renderforcnn", "crop", "jitter"]
MATERIALIZED = {**VALUES["jitter"], "materialize": True}


@pytest.fixture(scope="module")
def original(tmp_path_factory):
    """A work directory with its synthetic datasets inside, through ``jitter``; its digests."""
    return _build(tmp_path_factory.mktemp("original") / "work")


def _build(workdir):
    for name in STEPS:
        execute_stage(name, workdir, values=VALUES[name], runner=quiet_runner())
    return workdir, tree_digests(workdir)


def _moved(tmp_path):
    """A work directory built in one place, copied with its datasets to another, the original
    deleted; and the original's digests."""
    source, digests = _build(tmp_path / "original" / "work")
    workdir = tmp_path / "elsewhere" / "work"
    shutil.copytree(source, workdir)
    shutil.rmtree(source)
    return workdir, digests


def test_roots_are_stored_relative_to_the_work_directory(original):
    workdir, _ = original
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        assert fh.attrs["root"] == "data/pascal3d"
    with h5py.File(workdir / "rendered.h5", "r") as fh:
        assert fh.attrs["root"] == "data/renderforcnn/syn_images_cropped_bkg_overlaid"
    with h5py.File(workdir / "crops.h5", "r") as fh:
        assert (fh.attrs["root"], fh.attrs["annotations"]) == ("data/pascal3d", "annotations.h5")


def test_moved_work_directory_is_up_to_date_and_rewrites_the_same_bytes(tmp_path):
    workdir, digests = _moved(tmp_path)
    for name in STEPS:
        assert plan_stage(name, workdir, VALUES[name]).up_to_date, name
    for name in ("prepare-pascal3d", "prepare-renderforcnn", "crop", "jitter"):
        result = execute_stage(name, workdir, values=VALUES[name], force=True, runner=quiet_runner())
        rel = result.output.relative_to(workdir).as_posix()
        assert output_digests(result.output)["."] == digests[rel], name


def test_moved_work_directory_reads_its_own_copy_of_the_images(tmp_path):
    workdir, digests = _moved(tmp_path)
    # materialised patches come from the copied photos
    execute_stage("jitter", workdir, values=MATERIALIZED, force=True, runner=quiet_runner())
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        image = fh["objects/image"][0].decode()
    photo = workdir / "data" / "pascal3d" / image
    assert photo.is_file()
    cv2.imwrite(str(photo), np.zeros(cv2.imread(str(photo)).shape, np.uint8))  # a black copy
    again = execute_stage("crop", workdir, values=VALUES["crop"], runner=quiet_runner())
    assert not again.skipped and any("images" in r for r in again.reasons), again.reasons
    with h5py.File(again.output, "r") as fh:
        rows = fh["object"][()]
        first = int(np.flatnonzero(rows == 0)[0]) if 0 in rows else None
        if first is not None:
            assert fh["images"][first].max() <= 8  # the black photo, not the original's
    assert output_digests(again.output)["."] != digests["crops.h5"]


@pytest.fixture
def external(original, tmp_path):
    """A work directory whose dataset lies outside it (an absolute root in annotations.h5)."""
    source, _ = original
    root = tmp_path / "datasets" / "pascal3d"
    shutil.copytree(source / "data" / "pascal3d", root)
    workdir = tmp_path / "work"
    execute_stage("prepare-pascal3d", workdir, values={"root": str(root)}, runner=quiet_runner())
    execute_stage("crop", workdir, values=VALUES["crop"], runner=quiet_runner())
    with h5py.File(workdir / "annotations.h5", "r") as fh:
        assert fh.attrs["root"] == str(root)
    return workdir, root


def test_removed_external_root_is_one_error_line_naming_it(external):
    workdir, root = external
    shutil.rmtree(root)
    for args in (cli_args("crop", VALUES["crop"]) + ["--force"],
                 cli_args("jitter", MATERIALIZED) + ["--force"]):
        result = cli(workdir, *args)
        line = assert_one_error_line(result, root, "dataset root of annotations.h5 not found",
                                        "posepipe prepare pascal3d --root DIR")
        assert line.startswith(f"posepipe: error: {root}: "), line
    assert (workdir / "crops.h5").is_file()  # nothing was lost


def test_lazy_training_source_names_a_removed_root(external):
    from posepipe.jitter.dataset import _SourceImages

    workdir, root = external
    shutil.rmtree(root)
    with pytest.raises(InputError, match="dataset root of annotations.h5 not found") as info:
        _SourceImages.read(workdir / "annotations.h5")
    assert str(root) in info.value.line()


def _roots_block(output: str) -> dict[str, list[str]]:
    """``{stage: [root, maybe "(not found)"]}`` of status's "dataset roots read:" block."""
    block = output.split("dataset roots read:\n", 1)[1].splitlines()[:-1]  # the last line: the workdir
    return {parts[0]: parts[1:] for parts in ([p for p in line.strip().split("  ") if p] for line in block)}


def test_status_shows_the_dataset_root_of_each_stage(original, external):
    result = cli(original[0], "status")
    assert result.exit_code == 0, result.output
    roots = _roots_block(result.output)
    assert roots["prepare pascal3d"] == ["data/pascal3d"]
    assert roots["prepare renderforcnn"] == ["data/renderforcnn/syn_images_cropped_bkg_overlaid"]
    assert roots["crop"] == ["data/pascal3d"] and roots["jitter"] == ["data/pascal3d"]
    workdir, root = external
    shutil.rmtree(root)
    result = cli(workdir, "status")
    assert result.exit_code == 0, result.output
    roots = _roots_block(result.output)
    assert roots["prepare pascal3d"] == roots["jitter"] == [str(root), "(not found)"]  # the --root it was made with
    crop_row = next(line for line in result.output.splitlines() if line.startswith("crop "))
    assert str(root) in crop_row and "dataset root of annotations.h5 not found" in crop_row
