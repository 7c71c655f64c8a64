"""posepipe.io.contracts: the named files, validated opening, hints built from the registry."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest

from posepipe.core import registry
from posepipe.core.errors import InputError
from posepipe.io import contracts as C

from helpers.paths import ROOT


def test_hints_name_the_producing_command():
    # written out here on purpose: the oracle is the CLI the user types, not the registry table
    assert C.rerun_hint("annotations") == "rerun `posepipe prepare pascal3d`"
    assert C.rerun_hint("rendered") == "rerun `posepipe prepare renderforcnn`"
    assert C.first_hint("crops") == "run `posepipe crop` first"
    assert C.first_hint("evaluations", "RUN") == "run `posepipe evaluate RUN` first"
    assert C.rerun_hint("jitter", suffix=" after x") == "rerun `posepipe jitter` after x"
    assert C.producer_command("runs") == "posepipe train"


def test_every_contract_has_a_registered_producer():
    for c in C.CONTRACTS.values():
        assert registry.entry(c.producer).name == c.producer


def test_open_input_missing_unreadable_and_incomplete(tmp_path):
    with pytest.raises(InputError, match="crops.h5 not found") as info:
        C.open_input(tmp_path / "crops.h5", "crops")
    assert info.value.hint == "run `posepipe crop` first" and "crops.h5" in str(info.value)
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="not a readable HDF5 file") as info:
        C.open_input(tmp_path / "junk.h5", "annotations")
    assert info.value.hint == "rerun `posepipe prepare pascal3d`" and "junk.h5" in str(info.value)
    with h5py.File(tmp_path / "a.h5", "w") as fh:
        fh.create_dataset("objects", data=np.zeros(3))  # a dataset where a group belongs
        fh.create_dataset("class", data=np.zeros(3))
    with pytest.raises(InputError, match="has no group 'objects'"):
        C.open_input(tmp_path / "a.h5", "annotations", require=("objects/",))
    with pytest.raises(InputError, match="has no dataset 'split'") as info:
        C.open_input(tmp_path / "a.h5", "crops", require=("class", "split"))
    assert info.value.hint == "rerun `posepipe crop`"
    with C.open_input(tmp_path / "a.h5", "crops", require=("class",)) as fh:
        assert C.dataset(fh, "class", tmp_path / "a.h5", "crops").shape == (3,)


def test_open_input_closes_the_file_it_rejects(tmp_path):
    path = tmp_path / "a.h5"
    with h5py.File(path, "w") as fh:
        fh.create_dataset("x", data=np.zeros(1))
    with pytest.raises(InputError):
        C.open_input(path, "crops", require=("y",))
    with h5py.File(path, "w") as fh:  # would fail while a read handle stays open
        fh.create_dataset("y", data=np.zeros(1))


def test_contract_columns_are_the_documented_ones():
    """Every dataset and attribute a contract names is in its row of docs/contracts.md."""
    rows = {}
    for line in (ROOT / "docs" / "contracts.md").read_text().splitlines():
        m = re.match(r"\| `([^`]+)`", line)
        if m:
            rows[m.group(1)] = line
    for c in C.CONTRACTS.values():
        key = c.file + ("/" if c.file in (C.RUNS, C.EVALUATIONS) else "")
        row = next(v for k, v in rows.items() if k.startswith(key.split("/<")[0]))
        for name in c.datasets + c.attrs:
            leaf = name.rstrip("/").split("/")[-1]
            documented = f"`{leaf}`" in row or f"`{leaf}/" in row or (leaf in C.ANGLES and "angles" in row)
            assert documented, (c.file, name)


def test_no_hand_written_rerun_hints():
    """Hints naming a producer are built from the registry (posepipe.io.contracts), not typed."""
    offenders = []
    for path in list((ROOT / "pipeline" / "posepipe").rglob("*.py")) + list((ROOT / "stages").rglob("*.py")):
        if path.name == "contracts.py" or path.parts[-2:] == ("core", "executor.py"):
            continue
        for no, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r"run `posepipe [a-z]", line):
                offenders.append(f"{path.relative_to(ROOT)}:{no}")
    assert not offenders, offenders


def test_the_annotations_hint_names_the_prepare_stage_of_the_files_data_set(tmp_path):
    path = tmp_path / "annotations.h5"
    with h5py.File(path, "w") as fh:
        fh.attrs["dataset"] = "objectnet3d"
        assert C.rerun_hint("annotations", attrs=fh.attrs) == "rerun `posepipe prepare objectnet3d`"
        fh.attrs["dataset"] = "nosuchset"  # no prepare stage of its own: the contract's producer
        assert C.rerun_hint("annotations", attrs=fh.attrs) == "rerun `posepipe prepare pascal3d`"
        fh.attrs["dataset"] = "objectnet3d"
    with pytest.raises(InputError) as err:
        C.open_input(path, "annotations", require=("objects/",))
    assert err.value.hint == "rerun `posepipe prepare objectnet3d`"
