"""posepipe.objectnet3d.detections: the toolbox's detections_<class>.txt files read (and written)
as VOCevaldetview_validation.m reads them: nine fields a line, angles in radians."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posepipe.core.errors import InputError
from posepipe.objectnet3d.detections import read_toolbox_detections, toolbox_detection_files

CLASSES = ("bottle", "can", "cup")


def test_a_hand_written_folder(tmp_path):
    (tmp_path / "detections_cup.txt").write_text(
        "n001_1 10 20 60.5 80 0.9 0.5235987756 -0.1745329252 3.1415926536\n"
        "\n"
        "n001_2\t1 1 5 5\t0.25 -3.1415926536 0 0\n")
    (tmp_path / "detections_bottle.txt").write_text("n001_3 2 3 4 5 0.5 0 1.5707963268 0\n")
    (tmp_path / "detections_can.txt").write_text("")  # a class without detections: evaluated, AP 0
    (tmp_path / "other.txt").write_text("not read\n")
    det = read_toolbox_detections(tmp_path, CLASSES)
    assert det.classes == ["bottle", "can", "cup"]  # the classes' order, those with a file
    assert det.image.tolist() == ["n001_3", "n001_1", "n001_2"] and det.cls.tolist() == ["bottle", "cup", "cup"]
    assert det.bbox.tolist() == [[2, 3, 4, 5], [10, 20, 60.5, 80], [1, 1, 5, 5]]
    assert det.score.tolist() == [0.5, 0.9, 0.25]
    # the file's radians as degrees
    assert det.azimuth == pytest.approx([0.0, 30.0, -180.0])
    assert det.elevation == pytest.approx([90.0, -10.0, 0.0])
    assert det.theta == pytest.approx([0.0, 180.0, 0.0])


def test_one_file_alone(tmp_path):
    path = tmp_path / "detections_can.txt"
    path.write_text("a 1 1 9 9 0.5 0 0 0\n")
    det = read_toolbox_detections(path, CLASSES)
    assert det.classes == ["can"] and len(det) == 1


@pytest.mark.parametrize("text, problem", [
    ("a 1 1 9 9 0.5 0 0\n", "line 1: 8 fields, expected 9"),
    ("a 1 1 9 9 0.5 0 0 0\nb 1 1 9 9 high 0 0 0\n", "line 2: a non-numeric value"),
    ("a 1 1 9 9 nan 0 0 0\n", "line 1: a NaN or infinite value"),
    ("a 9 1 1 9 0.5 0 0 0\n", "line 1: x2 < x1 or y2 < y1"),
])
def test_bad_lines_are_one_line_naming_the_file_and_the_line(tmp_path, text, problem):
    path = tmp_path / "detections_cup.txt"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        read_toolbox_detections(tmp_path, CLASSES)
    line = info.value.line()
    assert "\n" not in line and str(path) in line and problem in line


def test_a_folder_without_files_and_a_file_of_an_unknown_class(tmp_path):
    with pytest.raises(InputError, match="holds no detections_<class>.txt files"):
        read_toolbox_detections(tmp_path, CLASSES)
    with pytest.raises(InputError, match="detections folder not found"):
        read_toolbox_detections(tmp_path / "gone", CLASSES)
    (tmp_path / "detections_sofa.txt").write_text("a 1 1 9 9 0.5 0 0 0\n")
    with pytest.raises(InputError, match="class 'sofa' is not a class of the annotations"):
        read_toolbox_detections(tmp_path, CLASSES)
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(InputError, match="not a toolbox detections file"):
        read_toolbox_detections(tmp_path / "x.txt", CLASSES)


def test_written_files_read_back(tmp_path):
    rows = {"cup": [("n1", 1.0, 2.0, 30.0, 40.0, 0.75, 350.0, 12.5, -4.0)], "can": []}
    for name, data in toolbox_detection_files(rows).items():
        (tmp_path / name).write_bytes(data)
    text = (tmp_path / "detections_cup.txt").read_text().split()
    assert text[0] == "n1" and float(text[6]) == pytest.approx(math.radians(350.0), abs=1e-6)
    det = read_toolbox_detections(tmp_path, CLASSES)
    assert det.classes == ["can", "cup"]
    assert np.allclose([det.azimuth[0], det.elevation[0], det.theta[0]], [350.0, 12.5, -4.0], atol=1e-4)
