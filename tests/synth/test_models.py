"""posepipe.synth.models: ShapeNetCore folders (v1, v2), posepipe's own folder of its procedural
models, the seeded sample of models, the OBJ frame, and the models that cannot be rendered."""

from __future__ import annotations

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.pascal3d.layout import SYNSETS
from posepipe.synth.models import (
    ModelError,
    find_shapenet_models,
    load_mesh,
    model_md5,
    obj_frame,
    procedural_refs,
    select,
    write_builtin_folder,
)
from posepipe.synth.procedural_cad import procedural_model

from helpers.shapenet_folder import write_model, write_shapenet


@pytest.mark.parametrize("version", [1, 2])
def test_find_models_in_either_layout_sorted_by_id(tmp_path, version):
    ids = write_shapenet(tmp_path, {"car": 3, "chair": 2}, version)
    found = find_shapenet_models(tmp_path, ["car", "chair"])
    assert [r.model_id for r in found["car"]] == ids["car"] and len(found["chair"]) == 2
    mesh = load_mesh(found["car"][0], 1000)
    assert mesh.faces.shape == (12, 3) and np.abs(mesh.vertices).max(0).tolist() == pytest.approx([0.3, 0.15, 0.125])


def test_a_folder_that_is_not_shapenet_is_one_line_naming_it(tmp_path):
    (tmp_path / "models").mkdir()
    with pytest.raises(InputError, match="not a ShapeNetCore folder") as info:
        find_shapenet_models(tmp_path, ["car"])
    assert str(tmp_path) in info.value.line()
    with pytest.raises(InputError, match="not found"):
        find_shapenet_models(tmp_path / "nowhere", ["car"])


def test_models_that_cannot_be_rendered_raise_a_model_error_naming_the_file(tmp_path):
    root = tmp_path / SYNSETS["car"]
    write_model(root / "textureless")
    write_model(root / "badtexture")
    (root / "badtexture" / "images" / "texture0.jpg").write_bytes(b"not an image")
    write_model(root / "notexture")
    (root / "notexture" / "images" / "texture0.jpg").unlink()
    (root / "nofaces").mkdir()
    (root / "nofaces" / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (root / "noobj").mkdir()
    refs = {r.model_id: r for r in find_shapenet_models(tmp_path, ["car"])["car"]}
    assert load_mesh(refs["textureless"], 100).faces.shape == (12, 3)
    for mid, why in (("badtexture", "texture0.jpg: unreadable texture"), ("notexture", "texture0.jpg: unreadable"),
                     ("nofaces", "model.obj: the OBJ has no faces"), ("noobj", "noobj: model has no OBJ")):
        with pytest.raises(ModelError, match=why):
            load_mesh(refs[mid], 100)
    with pytest.raises(ModelError, match="12 faces, more than max_faces = 11"):
        load_mesh(refs["textureless"], 11)


def test_the_builtin_folder_holds_the_procedural_models_but_the_held_out_ones(tmp_path):
    ids = write_builtin_folder(tmp_path, ["car", "bus"], 4, heldout=[2])
    car = [model_md5(procedural_model("car", i)) for i in (0, 2, 3)]
    assert ids["car"] == car
    found = find_shapenet_models(tmp_path, ["car", "bus"])
    assert sorted(r.model_id for r in found["car"]) == sorted(car)
    ref = next(r for r in found["car"] if r.model_id == car[1])
    mesh = load_mesh(ref, 100000)
    model = procedural_model("car", 2)

    def triangles(vertices, faces):  # every triangle's corners, in a canonical order (the reader may reorder)
        return np.array(sorted(map(tuple, np.round(vertices[faces].reshape(len(faces), 9), 5))))

    np.testing.assert_allclose(triangles(mesh.vertices, mesh.faces), triangles(obj_frame(model.vertices), model.faces),
                               atol=2e-5)  # the OBJ holds %.6f
    assert [r.model_id for r in procedural_refs("car", 4, [2])] == car


def test_obj_frame_is_blenders_import_of_the_pascal3d_frame():
    # Pascal3D+ front (-y) -> OBJ +x, up (+z) -> OBJ +y, right (+x) -> OBJ -z
    np.testing.assert_allclose(obj_frame(np.array([[0, -1.0, 0], [0, 0, 1.0], [1.0, 0, 0]])),
                               [[1, 0, 0], [0, 1, 0], [0, 0, -1]])


def test_the_sample_of_models_is_seeded_and_in_id_order(tmp_path):
    write_shapenet(tmp_path, {"car": 8})
    models = find_shapenet_models(tmp_path, ["car"])["car"]
    a = select(models, 3, seed=0)
    assert a == select(models, 3, seed=0) and len(a) == 3 and [r.model_id for r in a] == sorted(r.model_id for r in a)
    assert {tuple(r.model_id for r in select(models, 3, seed=s)) for s in range(6)} != {tuple(r.model_id for r in a)}
    assert select(models, 0, seed=0) == models and select(models, 50, seed=0) == models
