"""Writing MATLAB v7.3 ``.mat`` files (HDF5 in MATLAB's own layout), with deterministic bytes.

MATLAB's ``save(..., '-v7.3')`` writes an HDF5 file behind a 512-byte user block that holds the
MAT header text, and stores every variable as follows (the layout of the real v7.3 record in
``../shared/pascal3d/records/left_000445.mat``):

- a double array: a float64 dataset with attribute ``MATLAB_class = "double"``, its shape the
  MATLAB shape reversed (MATLAB is column-major: a 1 x 4 row is an HDF5 (4, 1) dataset);
- a char row: a uint16 dataset (one code unit a character), ``MATLAB_class = "char"``,
  ``MATLAB_int_decode = 2``; a logical: uint8, ``MATLAB_class = "logical"``, ``MATLAB_int_decode = 1``;
- an empty value: a uint64 dataset holding its dimensions, ``MATLAB_empty = 1``;
- a 1 x 1 struct: a group (``MATLAB_class = "struct"``, ``MATLAB_fields`` the field names as
  variable-length arrays of single characters) whose members are the fields;
- a 1 x N struct array (N > 1): a group of the same attributes in which every field is an
  (N, 1) dataset of object references to the elements' values, stored in the group ``#refs#``;
- a 1 x N cell array: an (N, 1) dataset of references into ``#refs#``, ``MATLAB_class = "cell"``.

Values given to :func:`mat73_bytes`: ``dict`` (a 1 x 1 struct, fields in order), ``list`` of
dicts with the same keys (a 1 x N struct array), another ``list`` or a ``tuple`` (a cell row),
``str`` (a char row), ``bool`` (logical), int /
float / numpy arrays (double, a 1-D array a row), ``None`` or an empty array (an empty double).
"""

from __future__ import annotations

import io
from typing import Any

import h5py
import numpy as np

from posepipe.core.files import write_bytes_atomically

HEADER_TEXT = b"MATLAB 7.3 MAT-file, Platform: posepipe, Created by: posepipe synthetic data HDF5 schema 1.00 ."
USERBLOCK = 512
_FIELD_NAME = h5py.vlen_dtype(np.dtype("S1"))


def _header() -> bytes:
    """The 128 bytes MATLAB writes at the start of the user block: text, subsystem offset,
    version 0x0200 and the endian indicator."""
    return HEADER_TEXT.ljust(116, b" ") + b" " * 8 + b"\x00\x02" + b"IM"


class _Writer:
    def __init__(self, fh: h5py.File):
        self.fh = fh
        self.refs: h5py.Group | None = None
        self.count = 0

    def _ref_name(self) -> str:
        if self.refs is None:
            self.refs = self.fh.create_group("#refs#")
        name = _ref_label(self.count)
        self.count += 1
        return name

    def write(self, parent: h5py.Group, name: str, value: Any) -> None:
        if isinstance(value, dict):
            group = parent.create_group(name, track_order=True)
            self._fields(group, list(value))
            for key, item in value.items():
                self.write(group, key, item)
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            if len(value) == 1:
                self.write(parent, name, value[0])
                return
            keys = list(value[0])
            if any(list(v) != keys for v in value):
                raise ValueError(f"struct array {name!r}: elements differ in fields")
            group = parent.create_group(name, track_order=True)
            self._fields(group, keys)
            for key in keys:
                refs = []
                for element in value:
                    label = self._ref_name()
                    assert self.refs is not None
                    self.write(self.refs, label, element[key])
                    refs.append(self.refs[label].ref)
                data = np.array(refs, dtype=h5py.ref_dtype).reshape(len(refs), 1)
                group.create_dataset(key, data=data, track_times=False)
        elif isinstance(value, (list, tuple)):  # a 1 x N cell array
            refs = []
            for element in value:
                label = self._ref_name()
                assert self.refs is not None
                self.write(self.refs, label, element)
                refs.append(self.refs[label].ref)
            if not refs:
                self._empty(parent, name, "cell")
                return
            ds = parent.create_dataset(name, data=np.array(refs, dtype=h5py.ref_dtype).reshape(len(refs), 1),
                                       track_times=False)
            ds.attrs["MATLAB_class"] = np.bytes_(b"cell")
        elif isinstance(value, str):
            if not value:
                self._empty(parent, name, "char")
                return
            codes = np.array([ord(c) for c in value], dtype=np.uint16).reshape(len(value), 1)
            ds = parent.create_dataset(name, data=codes, track_times=False)
            ds.attrs["MATLAB_class"] = np.bytes_(b"char")
            ds.attrs["MATLAB_int_decode"] = np.int32(2)
        elif isinstance(value, (bool, np.bool_)):
            ds = parent.create_dataset(name, data=np.array([[np.uint8(bool(value))]]), track_times=False)
            ds.attrs["MATLAB_class"] = np.bytes_(b"logical")
            ds.attrs["MATLAB_int_decode"] = np.int32(1)
        else:
            array = np.zeros((0, 0)) if value is None else np.asarray(value, dtype=np.float64)
            if array.size == 0:
                self._empty(parent, name, "double")
                return
            if array.ndim < 2:
                array = array.reshape(1, -1)  # MATLAB keeps at least two dimensions; 1-D is a row
            ds = parent.create_dataset(name, data=np.ascontiguousarray(array.T), track_times=False)
            ds.attrs["MATLAB_class"] = np.bytes_(b"double")

    def _fields(self, group: h5py.Group, names: list[str]) -> None:
        group.attrs["MATLAB_class"] = np.bytes_(b"struct")
        fields = np.empty(len(names), dtype=object)
        for i, n in enumerate(names):
            fields[i] = np.frombuffer(n.encode(), dtype="S1").copy()
        group.attrs.create("MATLAB_fields", fields, dtype=_FIELD_NAME)

    @staticmethod
    def _empty(parent: h5py.Group, name: str, cls: str) -> None:
        ds = parent.create_dataset(name, data=np.array([0, 0], dtype=np.uint64), track_times=False)
        ds.attrs["MATLAB_class"] = np.bytes_(cls.encode())
        ds.attrs["MATLAB_empty"] = np.uint8(1)


def _ref_label(i: int) -> str:
    """MATLAB names the elements of ``#refs#`` a, b, ..., z, ba, bb, ... (base 26)."""
    letters = ""
    while True:
        letters = chr(ord("a") + i % 26) + letters
        i //= 26
        if i == 0:
            return letters


def mat73_bytes(variables: dict[str, Any]) -> bytes:
    """The bytes of a MAT v7.3 file holding ``variables`` (the value types of the module
    docstring); the same variables give the same bytes."""
    buffer = io.BytesIO()
    with h5py.File(buffer, "w", userblock_size=USERBLOCK, track_order=True) as fh:
        writer = _Writer(fh)
        for name, value in variables.items():
            writer.write(fh, name, value)
    data = bytearray(buffer.getvalue())
    data[:128] = _header()
    return bytes(data)


def save_mat73(path, variables: dict[str, Any]) -> None:
    """Write ``variables`` to ``path`` as MAT v7.3 (deterministic bytes), via a temporary file."""
    write_bytes_atomically(path, mat73_bytes(variables))
