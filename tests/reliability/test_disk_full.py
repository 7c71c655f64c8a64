"""A stage that fills the disk: one line naming the output, exit status 1, the previous output
kept byte for byte and no temporary file left (a small tmpfs as the full disk; needs root). The
command runs in a process of its own, so that its exit is the real one: a cutting thread still
in OpenCV at exit aborts the process."""

import hashlib
import os
import shutil
import subprocess
import sys

import pytest

from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.testing.jitter_fixture import FixtureObject, write_fixture

POSEPIPE = [sys.executable, "-c", "from posepipe.cli.app import main; main(prog_name='posepipe')"]
OBJECTS = [FixtureObject(azimuth=30.0, elevation=10.0, theta=0.0),
           FixtureObject(azimuth=200.0, elevation=20.0, theta=5.0, px=150.0, py=130.0)]


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a small tmpfs")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(disk)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _digest(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _jitter_work(work):
    write_fixture(work, OBJECTS, crop_size=64)
    execute_stage("jitter", work, {"size": 32}, runner=Runner(jobs=1))  # the output a rerun must not lose


def _crop_work(work):
    one = Runner(jobs=1)
    execute_stage("synth-pascal3d", work, {"per_class": 24, "classes": ["car"]}, runner=one)  # tasks left at the error
    execute_stage("prepare-pascal3d", work, runner=one)
    execute_stage("crop", work, {"size": 32}, runner=one)  # the output a rerun must not lose


def _renderforcnn_work(work):
    one = Runner(jobs=1)
    execute_stage("synth-renderforcnn", work, {"per_class": 4, "classes": ["car"], "resolution_percentage": 10,
                                               "builtin": "procedural"}, runner=one)
    execute_stage("prepare-renderforcnn", work, {"size": 32}, runner=one)  # the output a rerun must not lose


# (id, stage, output, what makes the work directory and the output to keep, flags of the run that
# fills the disk: 224 px patches, 1024 px crops and renders; uncompressed crops are refused before
# any is cut, when their rows' space is reserved; LZ4 crops fill the disk while the cutting threads
# run; jitter's and Render-for-CNN's worker processes fill it with their shard files)
RUNS = [("jitter", "jitter", "jitter.h5", _jitter_work, ["--materialize", "--size", "224", "--codec", "none"]),
        ("crop", "crop", "crops.h5", _crop_work, ["--size", "1024", "--codec", "none"]),
        ("crop-lz4", "crop", "crops.h5", _crop_work, ["--size", "1024", "--codec", "lz4"]),
        ("renderforcnn", "prepare-renderforcnn", "rendered.h5", _renderforcnn_work,
         ["--size", "1024", "--codec", "none"])]
COMMANDS = {"prepare-renderforcnn": ["prepare", "renderforcnn"]}
# runs of the command that fills the disk: a process that had closed its output's file while the
# workers' shards still held the disk sometimes crashed as it exited (about one run in two)
TRIES = {"prepare-renderforcnn": 3}


@pytest.mark.parametrize("stage, output, make, fills", [run[1:] for run in RUNS], ids=[run[0] for run in RUNS])
def test_a_full_disk_is_one_line_and_the_previous_output_is_kept(small_disk, stage, output, make, fills):
    work = small_disk / "work"
    make(work)
    before = _digest(work / output)
    for _ in range(TRIES.get(stage, 1)):
        result = subprocess.run(POSEPIPE + COMMANDS.get(stage, [stage]) + ["--workdir", str(work), "--jobs", "2",
                                                                           "--force", *fills],
                                capture_output=True, text=True, env={**os.environ, "POSEPIPE_PROGRESS": "0"},
                                timeout=300)
        assert result.returncode == 1, result.stderr
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("posepipe: error:"), result.stderr
        assert "the disk is full" in lines[0] and f"{work / output}: {stage} failed" in lines[0], lines[0]
        assert _digest(work / output) == before
        assert not [p.name for p in work.iterdir() if p.name.startswith(".posepipe-tmp-")]
