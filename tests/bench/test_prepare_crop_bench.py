"""bench/prepare_crop.py's in-memory copy of a work directory's inputs (``--in-memory``): made
once, made again when the release or the annotations change."""

from __future__ import annotations

from pathlib import Path

from helpers.bench_scripts import load_bench_script


def _bench():
    return load_bench_script("prepare_crop")


def _work(tmp_path: Path) -> Path:
    work = tmp_path / "work"
    (work / "data" / "pascal3d" / "Images").mkdir(parents=True)
    (work / "annotations.h5").write_bytes(b"annotations")
    (work / "data" / "pascal3d" / "Images" / "a.jpg").write_bytes(b"a")
    (work / "crops.h5").write_bytes(b"an output: not copied")
    return work


def test_the_copy_holds_the_inputs_only_and_is_made_once(tmp_path):
    bench, work = _bench(), _work(tmp_path)
    copy = bench.in_memory_copy(work, tmp_path / "memory")
    assert (copy / "annotations.h5").read_bytes() == b"annotations"
    assert (copy / "data" / "pascal3d" / "Images" / "a.jpg").read_bytes() == b"a"
    assert not (copy / "crops.h5").exists()
    marker = copy / "data" / "pascal3d" / "Images" / "a.jpg"
    marker.write_bytes(b"left alone")  # a second call with nothing changed copies nothing
    assert bench.in_memory_copy(work, tmp_path / "memory") == copy
    assert marker.read_bytes() == b"left alone"


def test_a_changed_release_or_annotations_file_is_copied_again(tmp_path):
    bench, work = _bench(), _work(tmp_path)
    copy = bench.in_memory_copy(work, tmp_path / "memory")
    (work / "data" / "pascal3d" / "Images" / "b.jpg").write_bytes(b"b")
    (work / "annotations.h5").write_bytes(b"annotations, longer")
    bench.in_memory_copy(work, tmp_path / "memory")
    assert (copy / "data" / "pascal3d" / "Images" / "b.jpg").read_bytes() == b"b"
    assert (copy / "annotations.h5").read_bytes() == b"annotations, longer"
