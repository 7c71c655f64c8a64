"""ShapeNetCore's v1 and v2 layouts, Render-for-CNN's view files, and posepipe's own
ShapeNetCore-layout folder (written, found, loaded, rendered)."""

from __future__ import annotations

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.geometry.blender_camera import OBJ_FROM_PASCAL3D, camera_pose
from posepipe.geometry.render import render_view
from posepipe.geometry.shading import Lighting, PointLight
from posepipe.shapenet import (
    SYNSETS,
    ModelError,
    find_models,
    load_model,
    read_views,
    shapenet_model_id,
    write_shapenet_folder,
)
from posepipe.synth.procedural_cad import procedural_model

TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def test_v1_and_v2_layouts_sorted_by_model_id(tmp_path):
    chairs = tmp_path / SYNSETS["chair"]
    for model_id in ("bbb", "aaa"):
        (chairs / model_id).mkdir(parents=True)
        (chairs / model_id / "model.obj").write_text(TRIANGLE)
    (chairs / "ccc" / "models").mkdir(parents=True)
    (chairs / "ccc" / "models" / "model_normalized.obj").write_text(TRIANGLE)
    (chairs / "ddd").mkdir()  # a model folder without an OBJ
    found = find_models(tmp_path, ["chair", "car"])
    assert found["car"] == []
    assert [r.model_id for r in found["chair"]] == ["aaa", "bbb", "ccc", "ddd"]
    assert found["chair"][2].obj_path == chairs / "ccc" / "models" / "model_normalized.obj"
    assert found["chair"][2].model_dir == chairs / "ccc"
    assert all(r.cls == "chair" and r.synset == "03001627" for r in found["chair"])
    assert load_model(found["chair"][2]).faces.shape == (1, 3)
    with pytest.raises(ModelError, match="no model.obj") as err:
        load_model(found["chair"][3])
    assert str(chairs / "ddd") in err.value.line()


def test_a_folder_that_is_not_shapenet_is_one_line(tmp_path):
    (tmp_path / "ShapeNetCore.v2" / SYNSETS["car"]).mkdir(parents=True)
    with pytest.raises(InputError, match="not a ShapeNetCore folder") as err:
        find_models(tmp_path)
    assert str(tmp_path) in err.value.line() and "did you mean" in err.value.line()
    with pytest.raises(InputError, match="not found"):
        find_models(tmp_path / "absent")
    with pytest.raises(InputError, match="unknown class"):
        find_models(tmp_path / "ShapeNetCore.v2", ["cars"])


def test_view_files(tmp_path):
    good = tmp_path / "views.txt"
    good.write_text("45 20 0 2.0\n120\t40 3 2.5\n\n# a comment\n0 10 0 3  # trailing\n")
    views = read_views(good)
    assert [(v.azimuth, v.elevation, v.theta, v.distance) for v in views] == [
        (45, 20, 0, 2.0), (120, 40, 3, 2.5), (0, 10, 0, 3)]
    for text, message in (("45 20 0\n", "line 1: expected"), ("1 2 3 4\n45 x 0 2\n", "line 2: expected"),
                          ("1 2 3 -1\n", "distance must be positive"), ("1 90 0 2\n", "elevation"),
                          ("\n", "no views")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text)
        with pytest.raises(InputError, match=message) as err:
            read_views(bad)
        assert str(bad) in err.value.line()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapenet")
    models = {cls: [procedural_model(cls, i) for i in range(2)] for cls in ("car", "chair")}
    return root, models, write_shapenet_folder(root, models, seed=3)


def test_the_written_folder_round_trips(written):
    root, models, refs = written
    found = find_models(root, ["car", "chair"])
    assert {cls: sorted(r.model_id for r in v) for cls, v in found.items()} == {
        cls: sorted(r.model_id for r in v) for cls, v in refs.items()}
    for cls in ("car", "chair"):
        for ref, cad in zip(refs[cls], models[cls]):
            assert len(ref.model_id) == 32 and int(ref.model_id, 16) >= 0
            assert (ref.model_dir / "images").is_dir() and ref.obj_path.name == "model.obj"
            mesh = load_model(ref)
            assert len(mesh.faces) == len(cad.faces)
            textured = [m for m in mesh.materials if m.texture is not None]
            assert textured and all(m.texture.shape == (64, 64, 3) for m in textured)
            assert any(m.texture is None and m.kd is not None for m in mesh.materials[1:])  # Kd-only parts too
            extent = mesh.vertices.max(0) - mesh.vertices.min(0)
            assert np.linalg.norm(extent) == pytest.approx(1.0)
            # ShapeNet's aligned frame (+Y up, front +X), centred, unit box diagonal
            aligned = cad.vertices @ OBJ_FROM_PASCAL3D.T
            lo, hi = aligned.min(0), aligned.max(0)
            assert np.allclose(mesh.vertices, (aligned - (lo + hi) / 2) / np.linalg.norm(hi - lo), atol=1e-6)
    image = render_view(load_model(refs["car"][0]), camera_pose(30, 20, 0, 2.0),
                        Lighting(0.4, (PointLight((5.0, 3.0, 6.0), 3.0),)))
    covered = image[..., 3] > 0
    assert 2000 < covered.sum() < image.shape[0] * image.shape[1] / 2
    assert len(np.unique(image[covered][:, :3], axis=0)) > 50  # textures and shading, not flat colours


def test_the_written_bytes_and_ids_are_deterministic(written, tmp_path):
    root, models, refs = written
    again = write_shapenet_folder(tmp_path, models, seed=3)
    for cls in refs:
        for a, b in zip(refs[cls], again[cls]):
            assert a.model_id == b.model_id
            files = sorted(p.relative_to(a.model_dir) for p in a.model_dir.rglob("*") if p.is_file())
            assert files == sorted(p.relative_to(b.model_dir) for p in b.model_dir.rglob("*") if p.is_file())
            for rel in files:
                assert (a.model_dir / rel).read_bytes() == (b.model_dir / rel).read_bytes()
            textures = [(a.model_dir / "images" / f"texture{k}.png").read_bytes()
                        for k in range(len(list((a.model_dir / "images").iterdir())))]
            assert a.model_id == shapenet_model_id((a.model_dir / "model.obj").read_bytes(),
                                                   (a.model_dir / "model.mtl").read_bytes(), *textures)
    other = write_shapenet_folder(tmp_path / "other", models, seed=4)
    assert other["car"][0].model_id != refs["car"][0].model_id


def test_objectnet3d_classes_have_their_shapenet_synset_folders(tmp_path):
    """The synset table beside Pascal3D+'s 12: ObjectNet3D's can is ShapeNetCore's 02946921 (a
    folder of the written and the found models); a class without a synset is one line."""
    from posepipe.objectnet3d.layout import synset_table
    from posepipe.synth.objectnet3d import class_models

    assert synset_table()["can"] == "02946921" and synset_table()["car"] == SYNSETS["car"]
    written = write_shapenet_folder(tmp_path, {"can": list(class_models("can", 2))}, texture_size=4)
    assert [r.synset for r in written["can"]] == ["02946921"] * 2
    found = find_models(tmp_path, ["can", "car"])
    assert sorted(r.model_id for r in found["can"]) == sorted(r.model_id for r in written["can"])
    with pytest.raises(InputError, match="unknown class 'spoon' \\(no ShapeNet synset\\)"):
        find_models(tmp_path, ["spoon"])
