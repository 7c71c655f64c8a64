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
    """The reader's errors (posepipe.shapenet, tested there) reach the recipe as ModelError lines."""
    root = tmp_path / SYNSETS["car"]
    write_model(root / "badtexture")
    texture = root / "badtexture" / "images" / "texture0.jpg"
    texture.write_bytes(b"not an image")
    (root / "nofaces").mkdir()
    (root / "nofaces" / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    refs = {r.model_id: r for r in find_shapenet_models(tmp_path, ["car"])["car"]}
    for mid, path in (("badtexture", texture), ("nofaces", root / "nofaces" / "model.obj")):
        with pytest.raises(ModelError) as info:
            load_mesh(refs[mid], 100)
        assert str(path) in info.value.line()
    write_model(root / "big")
    with pytest.raises(ModelError, match="11"):
        load_mesh(find_shapenet_models(tmp_path, ["car"])["car"][0], 11)


def test_the_builtin_folder_holds_the_procedural_models_but_the_held_out_ones(tmp_path):
    ids = write_builtin_folder(tmp_path, ["car", "bus"], 4, heldout=[2])
    assert len(ids["car"]) == 3 and len(set(ids["car"])) == 3
    found = find_shapenet_models(tmp_path, ["car", "bus"])
    assert sorted(r.model_id for r in found["car"]) == sorted(ids["car"])
    # model order: procedural models 1, 3, 4 (the second held out), in ShapeNet's aligned frame
    for model_id, index in zip(ids["car"], (0, 2, 3)):
        ref = next(r for r in found["car"] if r.model_id == model_id)
        mesh = load_mesh(ref, 100000)
        model = procedural_model("car", index)
        assert len(mesh.faces) == len(model.faces)
        np.testing.assert_allclose(np.sort(mesh.vertices, axis=0), np.sort(obj_frame(model.vertices), axis=0),
                                   atol=2e-6)  # the OBJ holds %.6f
        assert any(m.texture is not None for m in mesh.materials)
    assert write_builtin_folder(tmp_path / "again", ["car", "bus"], 4, heldout=[2]) == ids  # the same bytes, ids
    assert len(procedural_refs("car", 4, [2])) == 3


def test_obj_frame_is_shapenets_aligned_frame_of_the_pascal3d_frame_centred_at_unit_diagonal():
    # Pascal3D+ front (-y) -> OBJ +x, up (+z) -> OBJ +y, right (+x) -> OBJ -z
    box = np.array([[x, y, z] for x in (-1.0, 3.0) for y in (-2.0, 0.0) for z in (0.0, 1.0)])
    out = obj_frame(box)
    assert np.linalg.norm(out.max(0) - out.min(0)) == pytest.approx(1.0)
    np.testing.assert_allclose((out.max(0) + out.min(0)) / 2, 0, atol=1e-12)
    scale = np.sqrt(16 + 4 + 1)
    np.testing.assert_allclose(out.max(0) - out.min(0), np.array([2.0, 1.0, 4.0]) / scale)  # (-y, z, -x) extents


def test_the_sample_of_models_is_seeded_and_in_id_order(tmp_path):
    write_shapenet(tmp_path, {"car": 8})
    models = find_shapenet_models(tmp_path, ["car"])["car"]
    a = select(models, 3, seed=0)
    assert a == select(models, 3, seed=0) and len(a) == 3 and [r.model_id for r in a] == sorted(r.model_id for r in a)
    assert {tuple(r.model_id for r in select(models, 3, seed=s)) for s in range(6)} != {tuple(r.model_id for r in a)}
    assert select(models, 0, seed=0) == models and select(models, 50, seed=0) == models
