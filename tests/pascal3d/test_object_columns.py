"""posepipe.pascal3d.annotations.ObjectColumns: rows kept column-wise in compact arrays write the
same annotations.h5 columns as the list of row dicts, at about the bytes of those columns."""

from __future__ import annotations

import math

import h5py
import numpy as np

from posepipe.pascal3d.annotations import (
    BOOL_COLUMNS,
    FLOAT_COLUMNS,
    INT_COLUMNS,
    STRING_COLUMNS,
    ObjectColumns,
    write_object_columns,
)


def _rows(n: int) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        row = {name: f"Images/n{i // 2:08d}_{name}.JPEG" for name in STRING_COLUMNS}
        row.update({"class": ["bottle", "cup", "tasse à café"][i % 3], "split": ["train", "", "test"][i % 3]})
        row.update({name: float(rng.uniform(-180, 360)) for name in FLOAT_COLUMNS})
        row["distance"] = math.nan if i % 4 == 0 else 5.0
        row.update({name: bool(rng.uniform() < 0.5) for name in BOOL_COLUMNS})
        row.update({name: int(rng.integers(0, 100)) for name in INT_COLUMNS})
        row["bbox"] = (1.0, 2.5, 30.0 + i, 40.0)
        row["bbox_clipped"] = np.array([1.0, 2.5, 30.0, 40.0])
        rows.append(row)
    return rows


def test_the_columns_write_what_the_dicts_write(tmp_path):
    rows = _rows(25)
    columns = ObjectColumns()
    for row in rows:
        columns.append(row)
    assert len(columns) == 25
    with h5py.File(tmp_path / "dicts.h5", "w") as a, h5py.File(tmp_path / "columns.h5", "w") as b:
        write_object_columns(a, rows)
        write_object_columns(b, columns)
    with h5py.File(tmp_path / "dicts.h5", "r") as a, h5py.File(tmp_path / "columns.h5", "r") as b:
        assert sorted(a) == sorted(b)
        for name in a:
            x, y = a[name][()], b[name][()]
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), name


def test_an_object_costs_about_the_bytes_of_its_columns():
    columns = ObjectColumns()
    rows = _rows(200)
    for row in rows:
        columns.append(row)
    numbers = 8 * (len(FLOAT_COLUMNS) + 8) + len(BOOL_COLUMNS) + sum(np.dtype(t).itemsize for t in INT_COLUMNS.values())
    text = sum(len(str(r[name]).encode()) for r in rows for name in STRING_COLUMNS) / len(rows)
    per_object = columns.nbytes() / len(rows)
    assert per_object == numbers + text + 8 * len(STRING_COLUMNS)  # the string columns' end offsets
    assert per_object < 600  # a row dict of these columns is several KiB
    assert columns.strings("class")[2] == "tasse à café" and columns.strings("split")[1] == ""
    assert columns.numbers("bbox").shape == (200, 4) and columns.numbers("bbox")[3, 2] == 33.0


def test_no_rows():
    columns = ObjectColumns()
    assert len(columns) == 0 and columns.strings("class") == [] and columns.numbers("bbox").shape == (0, 4)
    assert columns.numbers("truncated").dtype == bool and columns.numbers("index").dtype == np.int32
