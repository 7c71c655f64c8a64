"""The OBJ + MTL reader on files of ShapeNet's exact format written here, and on the real
ShapeNet v1 chair of Render-for-CNN's demo (skipped when ../shared is absent)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from posepipe.shapenet import ModelError, read_obj

from helpers.paths import SHARED

SAMPLE = SHARED / "renderforcnn" / "demo_render" / "sample_model"


def write_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.ascontiguousarray(np.asarray(rgb, np.uint8)[:, :, ::-1]))


@pytest.fixture
def model(tmp_path):
    """A v1-style model folder: a quad (v/vt), a pentagon (v//vn, negative indices), a triangle
    without usemtl, two materials (one textured through ../images/, one Kd), smoothing groups."""
    folder = tmp_path / "03001627" / "abc"
    write_png(folder / "images" / "texture0.png", [[[255, 0, 0], [0, 255, 0]]])
    (folder / "model.mtl").write_text(
        "# Blender MTL File: 'blank.blend'\n\nnewmtl wood\nNs 96.078431\nKa 0 0 0\nKd 0.640000 0.640000 0.640000\n"
        "Ks 0.5 0.5 0.5\nd 1.000000\nillum 2\nmap_Kd ../images/texture0.png\n\n"
        "newmtl paint\nKd 0.1 0.2 0.3\nillum 1\n")
    (folder / "model.obj").write_text(
        "# Blender v2.71 (sub 0) OBJ File: 'blank.blend'\nmtllib model.mtl\no mesh1\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\n"
        "usemtl wood\ns 1\nf 1/1 2/2 3/3 4/4\n"
        "v 2 0 0\nv 3 0 0\nv 3 1 0\nv 2.5 2 0\nv 2 1 0\n"
        "usemtl paint\ns off\nf -5//1 -4//1 -3//1 -2//1 -1//1\n"
        "v 5 5 5\nf 1/1/1 2/2/1 -1/4/1\n")
    return folder


def test_faces_materials_uvs_and_smoothing(model):
    mesh = read_obj(model / "model.obj")
    assert mesh.vertices.shape == (10, 3)
    # quad -> 2 triangles, pentagon -> 3 (a fan from its first corner), triangle -> 1
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [4, 7, 8], [0, 1, 9]]
    names = [m.name for m in mesh.materials]
    assert [names[i] for i in mesh.face_material] == ["wood", "wood", "paint", "paint", "paint", "paint"]
    assert mesh.face_smooth.tolist() == [True, True, False, False, False, False]
    assert np.allclose(mesh.uvs[1], [[0, 0], [1, 1], [0, 1]])
    assert np.isnan(mesh.uvs[2:5]).all() and np.allclose(mesh.uvs[5], [[0, 0], [1, 0], [0, 1]])
    wood = mesh.materials[names.index("wood")]
    assert wood.texture is not None and wood.texture.tolist() == [[[255, 0, 0], [0, 255, 0]]]
    assert wood.kd == (0.64, 0.64, 0.64) and wood.ns == pytest.approx(96.078431) and wood.illum == 2
    assert wood.hardness == 48 and wood.specular_intensity == 1.0 and wood.diffuse_intensity == 0.8
    paint = mesh.materials[names.index("paint")]
    assert paint.texture is None and paint.kd == (0.1, 0.2, 0.3) and paint.specular_intensity == 0.5


@pytest.mark.parametrize("written", ["../images/texture0.png", "./images/texture0.png", "images/texture0.png",
                                     "/home/someone/shapenet/images/texture0.png",
                                     "C:\\Users\\someone\\images\\texture0.png", "-s 1 1 1 ./images/texture0.png"])
def test_texture_paths_as_shapenet_writes_them(model, written):
    mtl = (model / "model.mtl").read_text().replace("../images/texture0.png", written)
    (model / "model.mtl").write_text(mtl)
    mesh = read_obj(model / "model.obj")
    wood = next(m for m in mesh.materials if m.name == "wood")
    assert wood.texture_path == str(model / "images" / "texture0.png")


def test_the_mtl_of_the_obj_s_name_is_read_without_mtllib(model):
    obj = (model / "model.obj").read_text().replace("mtllib model.mtl\n", "")
    (model / "model.obj").write_text(obj)
    assert any(m.texture is not None for m in read_obj(model / "model.obj").materials)


@pytest.mark.parametrize("edit,message", [
    (lambda o, m: (o.replace("v 1 0 0", "v 1 zero 0"), m), "not numbers"),
    (lambda o, m: (o.replace("f 1/1 2/2 3/3 4/4", "f 1/1 2/2 30/3"), m), "refers to vertex 30"),
    (lambda o, m: (o.replace("f 1/1 2/2 3/3 4/4", "f 1/1 2/2"), m), "fewer than 3 corners"),
    (lambda o, m: ("".join(x + "\n" for x in o.splitlines() if not x.startswith("f ")), m), "no faces"),
    (lambda o, m: (o, m.replace("texture0.png", "missing.png")), "texture '../images/missing.png' not found"),
    (lambda o, m: (o.replace("mtllib model.mtl", "mtllib other.mtl"), m), "material library 'other.mtl' not found"),
    (lambda o, m: (o, m.replace("Kd 0.1 0.2 0.3", "Kd 0.1 red")), "bad Kd line"),
])
def test_a_bad_model_is_one_model_error_naming_the_file(model, edit, message):
    obj, mtl = edit((model / "model.obj").read_text(), (model / "model.mtl").read_text())
    (model / "model.obj").write_text(obj)
    (model / "model.mtl").write_text(mtl)
    with pytest.raises(ModelError, match=message) as err:
        read_obj(model / "model.obj")
    assert str(model) in err.value.line() and "\n" not in err.value.line()


def test_an_undecodable_texture_and_too_many_faces(model):
    with pytest.raises(ModelError, match="more than the limit of 5"):
        read_obj(model / "model.obj", max_faces=5)
    (model / "images" / "texture0.png").write_bytes(b"not an image")
    with pytest.raises(ModelError, match="cannot be decoded") as err:
        read_obj(model / "model.obj")
    assert "texture0.png" in err.value.line()


@pytest.mark.skipif(not (SAMPLE / "model.obj").exists(), reason="../shared/renderforcnn absent")
def test_the_real_shapenet_v1_chair():
    mesh = read_obj(SAMPLE / "model.obj")
    assert mesh.faces.shape == (5356, 3) and mesh.vertices.shape == (1387, 3)
    used = {mesh.materials[i].name for i in np.unique(mesh.face_material)}
    assert used == {"material_0_1_8", "material_1_24", "material_2_2_8"}
    textured = [m for m in mesh.materials if m.texture is not None]
    assert sorted(m.texture_path.rsplit("/", 1)[-1] for m in textured) == ["texture0.jpg", "texture1.jpg"]
    assert all(m.texture.shape == (283, 283, 3) for m in textured)
    assert not np.isnan(mesh.uvs).any()
    assert mesh.face_smooth.mean() > 0.9
