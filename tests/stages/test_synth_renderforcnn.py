"""``synth renderforcnn``: Render-for-CNN's layout and names, the sources of models, the views
file, the densities' annotations, backgrounds, determinism over jobs and dask, the cache, resuming
after a kill, and bad input."""

from __future__ import annotations

import json
import os
import re
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.core.executor import execute_stage
from posepipe.core.parallel import Runner
from posepipe.pascal3d.layout import RENDERFORCNN_DIR, SYNSETS
from posepipe.synth.models import write_builtin_folder

from helpers.digests import output_digests
from helpers.processes import run_posepipe, start, wait_for
from helpers.shapenet_folder import write_model, write_shapenet

NAME = re.compile(r"^(\d{8})_([0-9a-z]+)_a(\d{3})_e(-?\d{2,3})_t(\d{3})_d(\d{3})\.jpg$")
SMALL = {"classes": ["car", "sofa"], "per_class": 8, "resolution_percentage": 12}


def quiet(jobs: int = 1, **kwargs) -> Runner:
    return Runner(jobs=jobs, show_progress=False, **kwargs)


def images(root: Path) -> dict[str, bytes]:
    tree = root / RENDERFORCNN_DIR
    return {p.relative_to(tree).as_posix(): p.read_bytes() for p in sorted(tree.rglob("*.jpg"))}


def synth_json(root: Path) -> dict:
    return json.loads((root / "synth.json").read_text())


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    work = tmp_path_factory.mktemp("rfc")
    return work, execute_stage("synth-renderforcnn", work, values=SMALL, runner=quiet()).output


def test_layout_names_and_the_builtin_shapenet_folder(rendered):
    _, root = rendered
    found = images(root)
    assert len(found) == 16
    for rel in found:
        synset, model, name = rel.split("/")
        m = NAME.match(name)
        assert m and m.group(1) == synset and m.group(2) == model, name
        assert synset in (SYNSETS["car"], SYNSETS["sofa"])
        image = cv2.imread(str(root / RENDERFORCNN_DIR / rel))
        assert image.ndim == 3 and image.shape[2] == 3 and min(image.shape[:2]) >= 8
    # the models: posepipe's ShapeNet folder of the procedural models, without the held-out sixth
    car = set(write_builtin_folder(root.parent / "again", ["car"], 6, [6])["car"])
    assert len(car) == 5
    assert {p.name for p in (root / RENDERFORCNN_DIR / SYNSETS["car"]).iterdir()} <= car
    assert {p.name for p in (root / "shapenet" / SYNSETS["car"]).iterdir()} == car
    assert all((p / "model.obj").is_file() and (p / "model.mtl").is_file() and any((p / "images").iterdir())
               for p in (root / "shapenet" / SYNSETS["car"]).iterdir())
    assert set(synth_json(root)["models"]["car"]) == car
    info = synth_json(root)
    assert info["classes"]["car"]["images"] == 8 and info["classes"]["car"]["models"] == 5
    assert info["skipped_models"] == 0 and info["source"] == "builtin" and info["views"] == "prior"
    assert info["distributions"]["car"]["views"] == "prior"


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=50) as local:
        yield local


def test_jobs_1_jobs_2_and_dask_write_the_same_bytes_and_a_rerun_does_nothing(rendered, tmp_path, cluster):
    work, root = rendered
    assert execute_stage("synth-renderforcnn", work, values=SMALL, runner=quiet()).skipped
    one = output_digests(root)
    two = execute_stage("synth-renderforcnn", tmp_path / "two", values=SMALL, runner=quiet(2))
    assert output_digests(two.output) == one
    dask = execute_stage("synth-renderforcnn", tmp_path / "dask", values=SMALL,
                         runner=quiet(backend="dask", scheduler=cluster.scheduler_address))
    assert output_digests(dask.output) == one
    other = execute_stage("synth-renderforcnn", tmp_path / "two", values={**SMALL, "seed": 5, "out": "b"})
    assert not set(images(other.output)) & set(images(root))


def test_truncation_none_changes_the_crops_not_the_views(rendered, tmp_path):
    _, root = rendered
    tight = execute_stage("synth-renderforcnn", tmp_path, values={**SMALL, "truncation": "none"}, runner=quiet())
    a, b = images(root), images(tight.output)
    assert list(a) == list(b) and sum(a[k] != b[k] for k in a) > 8


@pytest.mark.parametrize("version", [1, 2])
def test_a_shapenet_folder_with_a_sample_of_its_models_and_a_bad_model_skipped(tmp_path, version):
    root = tmp_path / "ShapeNetCore"
    ids = write_shapenet(root, {"car": 5, "chair": 2}, version)
    bad = root / SYNSETS["car"] / "zz-bad"
    bad.mkdir()
    (bad / ("model.obj" if version == 1 else "model_normalized.obj")).write_text("v 0 0 0\n")  # no faces
    if version == 2:
        (bad / "model_normalized.obj").rename(bad / "x.obj")
        write_model(bad, 2)
        (bad / "models" / "model_normalized.obj").write_text("v 0 0 0\n")
    lines = []
    values = {"classes": ["car", "chair"], "per_class": 6, "shapenet": str(root), "resolution_percentage": 12}
    out = execute_stage("synth-renderforcnn", tmp_path / "w", values=values, log=lines.append).output
    info = synth_json(out)
    assert info["classes"]["car"]["skipped_models"] == 1 and info["skipped_models"] == 1
    assert info["classes"]["car"]["models"] == 5 and info["classes"]["car"]["images"] == 5  # 6 over 6, one skipped
    assert sum("warning: skipped model zz-bad" in line and "no faces" in line for line in lines) == 1
    assert "zz-bad" in (out / "skipped_models.txt").read_text()
    assert {p.name for p in (out / RENDERFORCNN_DIR / SYNSETS["chair"]).iterdir()} == set(ids["chair"])
    assert not (out / "shapenet").exists()
    sampled = execute_stage("synth-renderforcnn", tmp_path / "w", values={**values, "models_per_class": 2, "out": "s"})
    assert len(list((sampled.output / RENDERFORCNN_DIR / SYNSETS["car"]).iterdir())) <= 2
    assert synth_json(sampled.output)["classes"]["car"]["images"] + \
        6 * synth_json(sampled.output)["classes"]["car"]["skipped_models"] // 2 >= 3
    with pytest.raises(InputError, match="no faces") as info_strict:
        execute_stage("synth-renderforcnn", tmp_path / "w", values={**values, "strict": True, "out": "t"})
    assert "zz-bad" in info_strict.value.line()
    assert not (tmp_path / "w" / "t").exists()


def test_views_file_renders_every_model_at_every_line(tmp_path):
    views = tmp_path / "views.txt"
    views.write_text("45 20 0 2.0\n120 40 3 2.5\n\n0 10 0 3\n240 25 2 2.4\n")
    out = execute_stage("synth-renderforcnn", tmp_path / "w",
                        values={**SMALL, "classes": ["chair"], "views": str(views), "models_per_class": 2}).output
    found = images(out)
    models = {rel.split("/")[1] for rel in found}
    assert len(models) == 2 and len(found) == 8
    angles = {tuple(NAME.match(rel.split("/")[2]).group(3, 4, 5, 6)) for rel in found}
    assert angles == {("045", "020", "000", "002"), ("120", "040", "357", "002"), ("000", "010", "000", "003"),
                      ("240", "025", "358", "002")}
    assert synth_json(out)["views"] == "views file"


def test_backgrounds_from_a_folder(tmp_path):
    folder = tmp_path / "sun"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(folder / f"b{k}.jpg"), (rng.random((300, 400, 3)) * 255).astype(np.uint8))
    cv2.imwrite(str(folder / "grey.jpg"), np.zeros((300, 400), np.uint8))
    out = execute_stage("synth-renderforcnn", tmp_path / "w", values={**SMALL, "backgrounds": str(folder)}).output
    assert synth_json(out)["backgrounds"] == {"images": 3, "grey_left_out": 1}
    assert len(images(out)) == 16


def test_the_densities_come_from_the_work_directorys_annotations_when_there(tmp_path):
    work = tmp_path / "w"
    execute_stage("synth-pascal3d", work, values={"classes": ["car"], "per_class": 60, "seed": 0})
    values = {**SMALL, "classes": ["car"]}
    prior = execute_stage("synth-renderforcnn", work, values={**values, "out": "p"}).output
    assert synth_json(prior)["views"] == "prior"
    execute_stage("prepare-pascal3d", work)
    auto = execute_stage("synth-renderforcnn", work, values={**values, "out": "a"}).output
    facts = synth_json(auto)["distributions"]["car"]
    assert facts["views"] == "annotations" and facts["objects"]["views"] >= 10 and len(facts["view_bandwidth"]) == 4
    assert facts["truncations"] == "annotations" and facts["objects"]["truncations"] >= 10
    assert images(auto).keys() != images(prior).keys()
    # an explicit file, and the prior on demand
    explicit = execute_stage("synth-renderforcnn", tmp_path / "other", values={
        **values, "viewpoints": str(work / "annotations.h5")}).output
    assert images(explicit) == images(auto)
    forced = execute_stage("synth-renderforcnn", work, values={**values, "out": "f", "viewpoints": "prior"}).output
    assert images(forced) == images(prior)


def test_bad_input_is_one_line_naming_the_file(tmp_path):
    def refused(values, match):
        with pytest.raises(InputError, match=match) as info:
            execute_stage("synth-renderforcnn", tmp_path / "w", values={**SMALL, **values})
        assert "\n" not in info.value.line()
        return info.value.line()

    (tmp_path / "not-shapenet" / "models").mkdir(parents=True)
    assert str(tmp_path / "not-shapenet") in refused({"shapenet": str(tmp_path / "not-shapenet")},
                                                     "not a ShapeNetCore folder")
    (tmp_path / "empty-bg").mkdir()
    assert str(tmp_path / "empty-bg") in refused({"backgrounds": str(tmp_path / "empty-bg")}, "no JPEG or PNG")
    views = tmp_path / "views.txt"
    views.write_text("45 20 0 2\n45 twenty 0 2\n")
    assert str(views) in refused({"views": str(views)}, r"line 2: expected 'azimuth elevation theta distance'")
    root = tmp_path / "ShapeNet"
    write_shapenet(root, {"car": 1, "sofa": 1})
    texture = next((root / SYNSETS["car"]).iterdir()) / "images" / "texture0.jpg"
    texture.write_bytes(b"broken")
    assert str(texture) in refused({"shapenet": str(root), "strict": True}, "texture image cannot be decoded")
    refused({"shapenet": str(root), "classes": ["bus"]}, r"no folder 02924116 \(bus\)")
    refused({"bandwidth": "wide"}, "bandwidth must be")
    refused({"classes": ["cars"]}, "classes")
    refused({"heldout_cad": [1, 2, 3, 4, 5, 6]}, "holds out every")
    refused({"viewpoints": str(tmp_path / "none.h5")}, "not found")
    assert not list((tmp_path / "w" / "data").iterdir())  # nothing half-written (no output, no temporary)


def test_a_killed_run_keeps_its_finished_models_and_the_rerun_finishes_the_rest(tmp_path):
    """SIGKILL mid-run: `posepipe status` counts the rendered images, the rerun renders only the other
    models (the finished ones' files are the same files, moved) and writes the uninterrupted bytes."""
    manifest = tmp_path / "m.toml"
    manifest.write_text("builtin_models = 16\nresolution_percentage = 12\n")
    args = ["synth", "renderforcnn", "--classes", "car,bus", "--per-class", "60", "--manifest", str(manifest),
            "--jobs", "1"]
    values = {"classes": ["car", "bus"], "per_class": 60, "builtin_models": 16, "resolution_percentage": 12}
    reference = output_digests(execute_stage("synth-renderforcnn", tmp_path / "ref", values=values).output)

    work = tmp_path / "w"
    log = tmp_path / "killed.log"
    proc = start(args, work, log)

    def done_lines() -> int:
        found = list(work.glob(".posepipe/scratch/synth-renderforcnn-*/work/done.tsv"))
        return len(found[0].read_text().splitlines()) if found else 0

    try:
        wait_for(lambda: done_lines() >= 3, proc, log, "three models rendered")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before the kill"
    output = work / "data" / "renderforcnn"
    assert not output.exists()
    tree = next(work.glob(".posepipe/scratch/synth-renderforcnn-*/work/tree")) / RENDERFORCNN_DIR
    kept = {p.relative_to(tree).as_posix(): p.stat().st_ino for p in tree.rglob("*.jpg")}
    assert len(kept) >= 9

    status = run_posepipe(["status"], work, tmp_path)
    row = next(line for line in status.output.splitlines() if line.startswith("synth renderforcnn"))
    assert re.search(r"\d+ of 120 images rendered by an interrupted run; the same command goes on from there "
                     r"\(an interrupted run with other settings\)", row), row

    done = run_posepipe(args, work, tmp_path)
    assert done.returncode == 0, done.output
    assert re.search(r"resuming: \d+ of 30 models already rendered", done.output)
    final = output / RENDERFORCNN_DIR
    assert {rel: (final / rel).stat().st_ino for rel in kept} == kept  # kept, not rendered again
    assert output_digests(output) == reference
