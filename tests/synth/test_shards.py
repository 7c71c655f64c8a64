"""posepipe.synth.shards: model folders installed whole, the done-list, what a reopened work folder
keeps, and the progress it reports."""

from __future__ import annotations

from posepipe.synth.models import ModelRef
from posepipe.synth.renderforcnn import ShardResult
from posepipe.synth.shards import DONE, Done, ShardStore, progress, read_done


def result(mid: str, files=2, planned=3, error=None) -> ShardResult:
    ref = ModelRef("car", mid, "shapenet")
    return ShardResult(ref, planned, tuple((f"{mid}-{k}.jpg", bytes([k])) for k in range(files)), empty=planned - files,
                       error=error)


def test_a_model_is_installed_whole_and_listed(tmp_path):
    store = ShardStore(tmp_path)
    assert store.open(models=3, images=9) == {}
    assert progress(tmp_path) == (0, 9)
    store.install(result("a"))
    store.install(result("b", files=0, error="model.obj: the OBJ has no faces"))
    folder = store.tree / "02958343" / "a"
    assert sorted(p.name for p in folder.iterdir()) == ["a-0.jpg", "a-1.jpg"]
    assert not (store.tree / "02958343" / "b").exists()
    done = read_done(tmp_path / DONE)
    assert done[("02958343", "a")] == Done("02958343", "a", 3, 2, 1, 0, 0, "")
    assert done[("02958343", "b")].error == "model.obj: the OBJ has no faces"
    assert progress(tmp_path) == (6, 9)


def test_reopening_keeps_listed_models_and_clears_the_rest(tmp_path):
    store = ShardStore(tmp_path)
    store.open(3, 9)
    store.install(result("a"))
    kept = (store.tree / "02958343" / "a" / "a-0.jpg").stat().st_ino
    unlisted = store.tree / "02958343" / "c"       # renamed into place, killed before its line
    unlisted.mkdir()
    half = store.tree / "02958343" / ".partial-d-123"  # killed while writing
    half.mkdir()
    with open(tmp_path / DONE, "a") as fh:
        fh.write("02958343\tz\t3\t3")  # a line cut by the kill
    done = ShardStore(tmp_path).open(3, 9)
    assert set(done) == {("02958343", "a")}
    assert not unlisted.exists() and not half.exists()
    assert (store.tree / "02958343" / "a" / "a-0.jpg").stat().st_ino == kept
    store.install(result("e"))  # the cut line is gone: the next line is whole
    assert set(read_done(tmp_path / DONE)) == {("02958343", "a"), ("02958343", "e")}


def test_move_into_the_output(tmp_path):
    store = ShardStore(tmp_path / "work")
    store.open(1, 3)
    store.install(result("a"))
    (tmp_path / "out").mkdir()
    store.move_into(tmp_path / "out")
    assert (tmp_path / "out" / "syn_images_cropped_bkg_overlaid" / "02958343" / "a" / "a-1.jpg").read_bytes() == b"\1"
    assert progress(tmp_path / "nothing") is None
