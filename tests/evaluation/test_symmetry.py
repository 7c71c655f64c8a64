"""posepipe.evaluation.symmetry: the class table, and the symmetry-aware error against a brute-force
oracle (scipy's Rotation over a dense sampling of the group) and for the invariances it promises."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posepipe.core.errors import InputError
from posepipe.evaluation import metrics as M
from posepipe.evaluation import symmetry as Y
from posepipe.pascal3d.layout import CLASSES

from helpers.paths import SHARED


def turn(deg) -> np.ndarray:
    """Rz(deg) from scipy (the oracle's own elementary rotation)."""
    deg = np.asarray(deg, dtype=np.float64)
    return Rotation.from_euler("z", deg[..., None] if deg.ndim else deg, degrees=True).as_matrix()


def oracle_error_deg(a: np.ndarray, b: np.ndarray, group_deg: np.ndarray) -> np.ndarray:
    """min over the sampled group elements S of scipy's magnitude of (A^-1 B S), degrees; a (N, 3, 3)."""
    relative = Rotation.from_matrix(a).inv() * Rotation.from_matrix(b)
    group = Rotation.from_euler("z", np.asarray(group_deg, dtype=np.float64)[:, None], degrees=True)
    n, m = len(a), len(group)
    products = relative[np.repeat(np.arange(n), m)] * group[np.tile(np.arange(m), n)]
    return np.rad2deg(products.magnitude()).reshape(n, m).min(axis=1)


CONTINUOUS = Y.ClassSymmetry("c", Y.CONTINUOUS, None, ("peers",))
TWO_FOLD = Y.ClassSymmetry("d2", Y.DISCRETE, 2, ("pascal3d-cad",))
THREE_FOLD = Y.ClassSymmetry("d3", Y.DISCRETE, 3, ("pascal3d-cad",))


# --------------------------------------------------------------------------- the table

def test_table_lists_objectnet3d_100_classes_with_pascal3d_12_and_its_symmetric_ones():
    table = Y.class_symmetries()
    assert len(table) == 100 and set(CLASSES) <= set(table)
    assert list(table) == sorted(table)  # the release's classes.txt order (alphabetical)
    pascal_symmetric = {c: table[c].describe() for c in CLASSES if table[c].symmetric}
    assert pascal_symmetric == {"bottle": "continuous about the up axis", "diningtable": "2-fold about the up axis"}
    peers = {c for c, s in table.items() if "peers" in s.sources}
    assert len(peers) == 22 and {"bottle", "can", "cup", "jar", "trash_bin", "plate"} <= peers
    assert all(table[c].kind == Y.CONTINUOUS for c in peers)
    assert all(s.sources for s in table.values())
    assert Y.symmetry_of("no-such-class").kind == Y.NONE


@pytest.mark.parametrize("row, message", [
    ("cup,round,,peers,", "unknown symmetry 'round'"),
    ("cup,continuous,1,peers,", "does not fit symmetry 'continuous'"),
    ("cup,discrete,1,peers,", "does not fit symmetry 'discrete'"),
    ("cup,none,,peers,", "does not fit symmetry 'none'"),
    ("cup,continuous,,a paper,", "is not one of"),
    ("cup,continuous,,,", "is not one of"),
])
def test_a_bad_table_row_is_one_line_naming_it(row, message):
    with pytest.raises(InputError, match=message) as info:
        Y.parse_table("# a comment\nclass,symmetry,order,source,note\n" + row + "\n", "t.csv")
    assert "t.csv: row 1 (cup)" in str(info.value)


def test_a_class_listed_twice_is_refused():
    with pytest.raises(InputError, match="row 2 .* listed twice"):
        Y.parse_table("class,symmetry,order,source,note\ncup,none,1,none-stated,\ncup,none,1,none-stated,\n")


# --------------------------------------------------------------------------- the error against the oracle

def test_continuous_closed_form_equals_the_brute_force_minimum_over_the_sampled_group():
    a = Rotation.random(200, random_state=1).as_matrix()
    b = Rotation.random(200, random_state=2).as_matrix()
    brute = oracle_error_deg(a, b, np.arange(0.0, 360.0, 0.1))
    ours = np.rad2deg(Y.symmetric_geodesic(a, b, CONTINUOUS))
    # the group's minimum is at most the sampled one, and the angle is smooth at its minimum, so
    # the sampled one (0.05 degrees of turn from it at most) is above it by far less than that
    assert np.all(ours <= brute + 1e-9) and np.all(brute - ours < 1e-3)
    plain = M.rotation_errors_deg(a, b)
    assert np.median(plain - ours) > 20.0  # the symmetry is not a no-op on random pairs


@pytest.mark.parametrize("symmetry", [TWO_FOLD, THREE_FOLD], ids=["2-fold", "3-fold"])
def test_discrete_error_equals_the_oracle_over_the_group(symmetry):
    a = Rotation.random(200, random_state=3).as_matrix()
    b = Rotation.random(200, random_state=4).as_matrix()
    group = 360.0 * np.arange(symmetry.order) / symmetry.order
    np.testing.assert_allclose(np.rad2deg(Y.symmetric_geodesic(a, b, symmetry)), oracle_error_deg(a, b, group),
                               atol=1e-7)


def test_no_symmetry_is_the_plain_geodesic_error():
    a = Rotation.random(50, random_state=5).as_matrix()
    b = Rotation.random(50, random_state=6).as_matrix()
    none = Y.ClassSymmetry("x", Y.NONE, 1, ("none-stated",))
    np.testing.assert_allclose(np.rad2deg(Y.symmetric_geodesic(a, b, none)), M.rotation_errors_deg(a, b), atol=1e-9)


# --------------------------------------------------------------------------- invariances

def test_continuous_error_ignores_any_turn_about_the_up_axis_and_a_change_of_camera():
    rng = np.random.default_rng(7)
    a = Rotation.random(100, random_state=8).as_matrix()
    b = Rotation.random(100, random_state=9).as_matrix()
    base = Y.symmetric_geodesic(a, b, CONTINUOUS)
    for phi in rng.uniform(-360, 360, 5):
        np.testing.assert_allclose(Y.symmetric_geodesic(a, b @ turn(phi), CONTINUOUS), base, atol=1e-9)
        np.testing.assert_allclose(Y.symmetric_geodesic(a @ turn(phi), b, CONTINUOUS), base, atol=1e-9)
    camera = Rotation.random(random_state=10).as_matrix()
    np.testing.assert_allclose(Y.symmetric_geodesic(camera @ a, camera @ b, CONTINUOUS), base, atol=1e-9)
    assert np.all(base <= M.rotation_errors_deg(a, b) * np.pi / 180 + 1e-12)
    # a turn about another axis is an error: a tilt of the up axis by 25 degrees is 25 degrees
    tilt = Rotation.from_euler("x", 25.0, degrees=True).as_matrix()
    np.testing.assert_allclose(np.rad2deg(Y.symmetric_geodesic(b @ tilt @ turn(70.0), b, CONTINUOUS)), 25.0,
                               atol=1e-9)


def test_discrete_error_ignores_its_own_turns_only():
    a = Rotation.random(100, random_state=11).as_matrix()
    b = Rotation.random(100, random_state=12).as_matrix()
    base = Y.symmetric_geodesic(a, b, TWO_FOLD)
    np.testing.assert_allclose(Y.symmetric_geodesic(a, b @ turn(180.0), TWO_FOLD), base, atol=1e-9)
    np.testing.assert_allclose(Y.symmetric_geodesic(b @ turn(180.0), b, TWO_FOLD), 0.0, atol=1e-7)
    # a quarter turn is not in the 2-fold group: 90 degrees away from both of its elements
    np.testing.assert_allclose(np.rad2deg(Y.symmetric_geodesic(b @ turn(90.0), b, TWO_FOLD)), 90.0, atol=1e-7)
    np.testing.assert_allclose(np.rad2deg(Y.symmetric_geodesic(b @ turn(120.0), b, THREE_FOLD)), 0.0, atol=1e-6)


def test_symmetric_errors_per_class_and_the_spectral_norm_evaluator():
    b = Rotation.random(4, random_state=13).as_matrix()
    a = b @ turn([100.0, 180.0, 100.0, 40.0])
    classes = ["bottle", "diningtable", "car", "can"]
    got = Y.symmetric_errors_deg(a, b, classes)
    np.testing.assert_allclose(got, [0.0, 0.0, 100.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(Y.symmetric_errors_deg(a, b, classes, M.SPECTRAL_NORM), got / np.sqrt(2), atol=1e-9)
    assert Y.symmetric_classes(["car", "can", "bottle", "can"]) == ["can", "bottle"]
    with pytest.raises(InputError, match="unknown error measure"):
        Y.symmetric_errors_deg(a, b, classes, "frobenius")


# --------------------------------------------------------------------------- the CAD models the table reads

def _surface(model, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tri = np.asarray(model.vertices, float)[np.asarray(model.faces, int)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(tri), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n))[:, None], rng.random(n)[:, None]
    t = tri[pick]
    return t[:, 0] * (1 - r1) + t[:, 1] * (r1 * (1 - r2)) + t[:, 2] * (r1 * r2)


def _turned_distance(model, deg: float) -> float:
    """Mean nearest-point distance of a surface sample to itself turned by ``deg`` about the up
    axis (through the middle of its footprint), over that of a second sample unturned."""
    from scipy.spatial import cKDTree

    def chamfer(p, q):
        return 0.5 * (cKDTree(q).query(p)[0].mean() + cKDTree(p).query(q)[0].mean())

    p, q = _surface(model, 2000, 0), _surface(model, 2000, 1)
    centre = np.r_[0.5 * (p[:, :2].min(0) + p[:, :2].max(0)), 0.0]
    p, q = p - centre, q - centre
    return chamfer(p, p @ turn(deg).T) / chamfer(p, q)


@pytest.mark.skipif(not (SHARED / "pascal3d/CAD/bottle.mat").exists(), reason="../shared/pascal3d absent")
def test_pascal3d_cad_models_show_the_symmetries_the_table_states():
    """The table's pascal3d-cad rows: bottles unchanged by turns about the up axis (5 of 8 within
    the sampling noise at every angle tried, all 8 by the half turn), every diningtable by the
    half turn; a car-like class (bus) is not (its front and back differ)."""
    from posepipe.pascal3d.cad import read_cad_mat

    cad = SHARED / "pascal3d/CAD"
    bottles = read_cad_mat(cad / "bottle.mat", "bottle")
    assert len(bottles) == 8
    every_angle = [max(_turned_distance(m, d) for d in (45.0, 90.0, 180.0)) for m in bottles]
    assert sum(r < 1.1 for r in every_angle) == 5
    assert all(_turned_distance(m, 180.0) < 1.7 for m in bottles)
    tables = read_cad_mat(cad / "diningtable.mat", "diningtable")
    assert len(tables) == 6 and all(_turned_distance(m, 180.0) < 1.1 for m in tables)
    buses = read_cad_mat(cad / "bus.mat", "bus")
    assert all(_turned_distance(m, 90.0) > 3.0 for m in buses)


def test_the_evaluate_document_lists_the_tables_symmetric_classes():
    """docs/evaluate.md's summary of the table names the same classes as the table."""
    from helpers.paths import ROOT

    text = (ROOT / "docs/evaluate.md").read_text()
    rows = {line.split("|")[1].strip(): line.split("|")[2] for line in text.splitlines()
            if line.startswith("| continuous") or line.startswith("| discrete")}
    table = Y.class_symmetries()
    listed = {kind: {c.strip() for c in names.split(",")} for kind, names in rows.items()}
    assert listed["continuous"] == {c for c, s in table.items() if s.kind == Y.CONTINUOUS}
    assert listed["discrete, 2-fold"] == {c for c, s in table.items() if s.kind == Y.DISCRETE and s.order == 2}
    assert f"the other {sum(not s.symmetric for s in table.values())}" in text
