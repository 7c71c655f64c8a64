"""A small constructed work directory for the evaluate and report stages, and a fake predictor.

:func:`make_workdir` writes ``annotations.h5``, ``crops.h5``, source images and a run folder whose
trials hold ``fake.npz``: :class:`FakePredictor` (put in place of the stage's predictor loader,
``posepipe.stages.evaluate.PREDICTOR_LOADER``) reads a code from each (constant-colour) crop and
returns the rotation the test chose for it, so every error is known exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from posepipe.io.h5 import write_strings

SIZE = 8


# --------------------------------------------------------------------------- oracle rotations

def camera_rotation(az, el, th):
    """Independent oracle of Rz(-th) Rx(90 + el) Rz(-az): intrinsic ZXZ Euler angles in scipy."""
    return Rotation.from_euler("ZXZ", np.stack([-np.asarray(th), 90 + np.asarray(el), -np.asarray(az)], -1),
                               degrees=True).as_matrix()


def paper_rotation(az, el, th):
    """Independent oracle of Rz(th) Rx(el) Rz(az)."""
    return Rotation.from_euler("ZXZ", np.stack([np.asarray(th), np.asarray(el), np.asarray(az)], -1),
                               degrees=True).as_matrix()


def perturb(rotations, angles_deg, seed):
    """R @ exp(angle * random axis): geodesic distance exactly ``angle`` from R."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(len(angles_deg), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    delta = Rotation.from_rotvec(axes * np.deg2rad(np.asarray(angles_deg))[:, None]).as_matrix()
    return rotations @ delta


# --------------------------------------------------------------------------- the fake predictor

class FakePredictor:
    def __init__(self, trial_dir: Path, device="cpu"):
        data = np.load(Path(trial_dir) / "fake.npz")
        self.table = data["rotations"]  # (codes, 3, 3) in self.convention
        self.convention = str(data["convention"])
        self.classes = [str(c) for c in data["classes"]]
        self.image_size = SIZE
        self.with_probabilities = bool(data["probabilities"])
        self.calls = 0

    def predict(self, images, classes, batch_size=64):
        assert images.dtype == np.uint8 and images.shape[1:] == (SIZE, SIZE, 3)
        assert len(classes) == len(images)
        codes = images[:, SIZE // 2, SIZE // 2, 0].astype(int) * 256 + images[:, SIZE // 2, SIZE // 2, 1]
        probs = np.tile(np.array([[0.7, 0.1, 0.1, 0.1]]), (len(images), 1)) if self.with_probabilities else None
        return {"rotation": self.table[codes], "probabilities": probs}



def code_colour(code: int) -> tuple[int, int, int]:
    return (code // 256, code % 256, 77)


# --------------------------------------------------------------------------- the work directory

CASES = [  # class, split, error of trial 0 (degrees), error of trial 1, difficult
    ("car", "test", 5.0, 7.0, False),
    ("car", "test", 10.0, 12.0, False),
    ("car", "test", 40.0, 20.0, False),
    ("bus", "test", 2.0, 3.0, False),
    ("bus", "test", 50.0, 60.0, False),
    ("car", "train", 1.0, 1.0, False),  # not in the test split
]


# the paper's protocol (manifests/prepare_pascal3d.toml), as prepare records it
PROTOCOL = {"train": ["imagenet:train", "imagenet:val"], "val": ["pascal:train"], "test": ["pascal:val"]}


def make_workdir(root: Path, cases=CASES, trials=2, convention="camera", seed=0, classes=("car", "bus"),
                 truncated=(), uncropped=()) -> Path:
    """annotations.h5, crops.h5, images and runs/fake/ with ``trials`` trials; returns the workdir.

    ``truncated``: the cases (indices) flagged truncated; ``uncropped``: the cases crops.h5 lacks
    (as the crop stage leaves truncated and occluded objects out), which ``posepipe evaluate``
    must cut from the images for a test set that has them."""
    rng = np.random.default_rng(seed)
    workdir = root / "work"
    dataset = root / "dataset"
    (dataset / "Images").mkdir(parents=True)
    workdir.mkdir()
    n = len(cases)
    az = rng.uniform(0, 360, n)
    el = rng.uniform(-20, 40, n)
    th = rng.uniform(-15, 15, n)
    rot = camera_rotation(az, el, th)
    rot_paper = paper_rotation(az, el, th)
    # one image per object, the object's box painted with its code (margin so crops stay constant)
    bboxes = np.zeros((n, 4))
    images = []
    for i in range(n):
        image = np.full((60, 80, 3), 200, np.uint8)
        x1, y1, x2, y2 = 11 + i, 13, 50 + i, 40
        bboxes[i] = (x1, y1, x2, y2)
        image[y1 - 4:y2 + 3, x1 - 4:x2 + 3] = code_colour(i)
        name = f"Images/{cases[i][0]}_pascal/img{i:03d}.png"
        (dataset / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dataset / name), image[:, :, ::-1])
        images.append(name)
    with h5py.File(workdir / "annotations.h5", "w") as fh:
        fh.attrs["root"] = str(dataset)
        fh.attrs["splits"] = json.dumps(PROTOCOL, sort_keys=True)
        g = fh.create_group("objects")
        write_strings(g, "class", [c[0] for c in cases])
        write_strings(g, "split", [c[1] for c in cases])
        write_strings(g, "source", ["pascal" if c[1] == "test" else "imagenet" for c in cases])
        write_strings(g, "image", images)
        write_strings(g, "record", [p.replace("Images", "Annotations").replace(".png", ".mat") for p in images])
        g["index"] = np.zeros(n, np.int64)
        g["bbox"] = bboxes
        g["azimuth"], g["elevation"], g["theta"] = az, el, th
        g["rotation"] = rot
        g["has_viewpoint"] = np.ones(n, bool)
        g["truncated"] = np.isin(np.arange(n), list(truncated))
        g["occluded"] = np.zeros(n, bool)
        g["difficult"] = np.array([c[4] for c in cases], bool)
        g["width"] = np.full(n, 80.0)
        g["height"] = np.full(n, 60.0)
        # what the crop stage reads to cut an object (posepipe.pascal3d.crops.read_crop_objects)
        g["bbox_clipped"] = bboxes
        g["focal"], g["viewport"] = np.ones(n), np.full(n, 3000.0)
        g["record_width"], g["record_height"] = np.full(n, 80, np.int32), np.full(n, 60, np.int32)
        g["quarter_turns"] = np.zeros(n, np.int8)
    kept = np.array([i for i in range(n) if i not in uncropped], dtype=np.int64)
    with h5py.File(workdir / "crops.h5", "w") as fh:
        crops = np.stack([np.full((SIZE, SIZE, 3), code_colour(i), np.uint8) for i in kept])
        fh["images"] = crops
        fh["object"] = kept
        write_strings(fh, "class", [cases[i][0] for i in kept])
        write_strings(fh, "split", [cases[i][1] for i in kept])
        fh["azimuth"], fh["elevation"], fh["theta"] = az[kept], el[kept], th[kept]
        fh["rotation"] = rot[kept]
        fh["rotation_paper"] = rot_paper[kept]
    run_dir = workdir / "runs" / "fake"
    run_dir.mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps({"model": "mg+", "repr": "axis-angle", "convention": convention,
                                                  "backbone": "small", "trials": trials,
                                                  "manifest": {"k": 16, "alpha": 10.0}}))
    for t in range(trials):
        trial = run_dir / f"trial-{t}"
        trial.mkdir()
        (trial / "model.pt").write_bytes(b"not a real model %d" % t)
        errors = np.array([c[2 + min(t, 1)] for c in cases])
        base = rot if convention == "camera" else rot_paper
        np.savez(trial / "fake.npz", rotations=perturb(base, errors, seed=100 + t), convention=convention,
                 classes=np.array(classes), probabilities=(t == 0))
    return workdir


def metrics_of(workdir: Path, name="fake", split="test") -> dict:
    return json.loads((workdir / "evaluations" / name / split / "metrics.json").read_text())
