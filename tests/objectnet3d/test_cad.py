"""posepipe.objectnet3d.cad (and pascal3d.cad's v7.3 reader): CAD/mat/<cls>.mat as MAT v5 and v7.3
and CAD/off/<cls>/NN.off with NN_<keypoint>.off give the same models."""

from __future__ import annotations

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.objectnet3d.cad import cad_sources, load_cad_class
from posepipe.pascal3d import cad as pascal3d_cad
from posepipe.synth.objectnet3d import cad_files, class_models


def _write(root, files):
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)


def _same(a, b, atol=0.0):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.vertices, y.vertices, atol=atol)
        np.testing.assert_array_equal(x.faces, y.faces)
        assert sorted(x.keypoints) == sorted(y.keypoints)
        for k in x.keypoints:
            np.testing.assert_allclose(x.keypoints[k], y.keypoints[k], atol=atol)


@pytest.fixture
def models():
    return list(class_models("cup", 3))


def test_v5_v73_and_off_files_give_the_same_models(tmp_path, models):
    _write(tmp_path / "v5", cad_files("cup", models, v73=False))
    _write(tmp_path / "v73", cad_files("cup", models, v73=True))
    v5, v73 = load_cad_class(tmp_path / "v5", "cup"), load_cad_class(tmp_path / "v73", "cup")
    assert models[0].keypoints  # the stand-in's keypoints travel too
    _same(models, v5)
    _same(v5, v73)
    (tmp_path / "v5" / "CAD" / "mat" / "cup.mat").unlink()
    off = load_cad_class(tmp_path / "v5", "cup")
    assert cad_sources(tmp_path / "v5", "cup")[0].name == "01.off"
    _same(v5, off, atol=5e-7)  # OFF files hold 6 decimals


def test_pascal3d_reader_reads_a_v73_cad_file(tmp_path, models):
    _write(tmp_path, cad_files("cup", models, v73=True))
    (tmp_path / "CAD" / "cup.mat").write_bytes((tmp_path / "CAD" / "mat" / "cup.mat").read_bytes())
    _same(pascal3d_cad.load_cad_class(tmp_path, "cup"), models)


def test_missing_and_misnumbered_models_are_one_line(tmp_path, models):
    with pytest.raises(InputError, match="no CAD models for class 'cup'"):
        load_cad_class(tmp_path, "cup")
    _write(tmp_path, cad_files("cup", models, v73=False))
    (tmp_path / "CAD" / "mat" / "cup.mat").unlink()
    (tmp_path / "CAD" / "off" / "cup" / "02.off").unlink()
    with pytest.raises(InputError, match=r"numbered \[1, 3\]"):
        load_cad_class(tmp_path, "cup")
