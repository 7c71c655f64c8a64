"""The stage cache: content digests of inputs, cache keys, and the stamp an output carries.

A stage's output is trusted only if its stamp's key equals the key computed now from:
stage name, stage version, effective manifest and the content digests of every input.
The stamp lives inside the output: HDF5 root attributes (``posepipe.*``) for ``h5`` outputs,
``posepipe-stage.json`` for folder outputs. Both are written last, just before the
temporary output is renamed into place, so an interrupted run never leaves a stamped file.

Content digests are SHA-256 of file bytes; a per-workdir table of (size, mtime_ns) lets
unchanged files skip re-hashing (the cheap short-cut of doit and make).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import threading
from pathlib import Path

from posepipe.core.files import write_bytes_atomically
from posepipe.core.manifest import canonical_json

STAMP_FILE = "posepipe-stage.json"
STAMP_DATASET = "_posepipe/stamp"  # a dataset, not an attribute: per-file digests can exceed 64 KiB


class DigestCache:
    """SHA-256 of files, memoised by (path, size, mtime_ns) in ``<workdir>/.posepipe/digests.json``."""

    def __init__(self, workdir: Path | None):
        self.path = Path(workdir) / ".posepipe" / "digests.json" if workdir else None
        self._table: dict[str, list] = {}
        self._dirty = False
        self._lock = threading.Lock()
        if self.path and self.path.exists():
            try:
                self._table = json.loads(self.path.read_text())
            except (OSError, ValueError):
                self._table = {}

    def file_digest(self, path: str | Path, resolved: str | None = None) -> str:
        """SHA-256 of a file's bytes; ``resolved``: its already resolved path (the memo key),
        when the caller knows it (:meth:`tree_digests` resolves a folder once, not every file)."""
        path = Path(path)
        return self._digest(path, os.stat(path), resolved or str(path.resolve()))

    def _digest(self, path: str | Path, st: os.stat_result, key: str) -> str:
        """:meth:`file_digest` of the file ``path`` whose ``os.stat`` is ``st`` and memo key ``key``."""
        entry = self._table.get(key)
        if entry and entry[0] == st.st_size and entry[1] == st.st_mtime_ns:
            return entry[2]
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        digest = h.hexdigest()
        with self._lock:
            self._table[key] = [st.st_size, st.st_mtime_ns, digest]
            self._dirty = True
        return digest

    def tree_digests(self, path: Path) -> dict[str, str]:
        """``{relative path: digest}`` for a file (key ``"."``) or every file below a folder.

        The stamp of a folder output (``posepipe-stage.json``) is left out: it changes with the
        stamp, not the content; so are the executor's temporary files (``.posepipe-tmp*``). A
        linked folder is not entered (as ``os.walk`` does not); a linked file counts as the file
        it names. The folder is resolved once: below it, a file that is no link resolves to the
        resolved folder + its relative path (its memo key, as :meth:`file_digest` would compute
        it). One ``os.scandir`` a folder, whose entries carry their own ``lstat``.
        """
        path = Path(path)
        if path.is_file():
            return {".": self.file_digest(path)}
        out: dict[str, str] = {}
        resolved_top = str(path.resolve())
        folders = [(str(path), "")]
        while folders:
            folder, prefix = folders.pop()
            with os.scandir(folder) as entries:
                for entry in entries:
                    rel = prefix + entry.name
                    if entry.is_dir(follow_symlinks=False):
                        folders.append((entry.path, rel + "/"))
                        continue
                    if entry.name.startswith(".posepipe-tmp") or rel == STAMP_FILE:
                        continue
                    st = entry.stat(follow_symlinks=False)
                    if stat.S_ISLNK(st.st_mode):
                        if entry.is_dir():  # a linked folder: not entered
                            continue
                        out[rel] = self.file_digest(entry.path)
                    else:
                        out[rel] = self._digest(entry.path, st, resolved_top + "/" + rel)
        return out

    def save(self) -> None:
        if not (self.path and self._dirty):
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomically(self.path, json.dumps(self._table).encode())
        self._dirty = False


def combine(digests: dict[str, str]) -> str:
    h = hashlib.sha256()
    for rel in sorted(digests):
        h.update(rel.encode())
        h.update(b"\0")
        h.update(digests[rel].encode())
        h.update(b"\n")
    return h.hexdigest()


def cache_key(stage_name: str, version: int, manifest: dict, input_digests: dict[str, dict[str, str]]) -> str:
    payload = json.dumps({"stage": stage_name, "version": version, "manifest": canonical_json(manifest),
                          "inputs": input_digests}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def make_stamp(stage_name: str, version: int, manifest: dict, key: str, inputs: dict[str, dict[str, str]],
               extra: dict | None = None) -> dict:
    """The stamp: everything needed to say later why an output is (not) up to date.

    ``inputs`` maps each input name to its per-file digests (so a stale stamp can name the
    changed file) and is stored with its combined digest.
    """
    return {
        "stage": stage_name,
        "version": version,
        "key": key,
        "manifest": manifest,
        "inputs": {name: {"digest": combine(files), "files": files} for name, files in inputs.items()},
        "extra": extra or {},
    }


class StampError(Exception):
    """The output exists but cannot be read as a posepipe output (truncated, foreign, corrupt)."""


def read_stamp(path: Path, kind: str) -> dict | None:
    """The stamp of an output, None if the output does not exist.

    Raises :class:`StampError` if something is there but is not a complete posepipe output.
    """
    path = Path(path)
    if kind == "dir":
        if not path.exists():
            return None
        stamp = path / STAMP_FILE
        if not path.is_dir():
            raise StampError("is a file where a folder output was expected")
        if not stamp.exists():
            raise StampError("has no posepipe-stage.json (not written by posepipe, or interrupted)")
        try:
            return json.loads(stamp.read_text())
        except (OSError, ValueError) as exc:
            raise StampError(f"posepipe-stage.json is unreadable: {exc}") from None
    if not path.exists():
        return None
    import h5py

    try:
        with h5py.File(path, "r") as fh:
            node = fh.get(STAMP_DATASET)
            text = None if node is None else bytes(node[()]).decode()
    except (OSError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise StampError(f"is not a readable HDF5 file ({exc.__class__.__name__}: truncated or foreign)") from None
    if text is None:
        raise StampError("is an HDF5 file without a posepipe stamp (not written by posepipe)")
    try:
        return json.loads(text)
    except ValueError:
        raise StampError("has a corrupt posepipe stamp") from None


def write_stamp(path: Path, kind: str, stamp: dict) -> None:
    """Write the stamp into a (temporary) output, flushed to disk."""
    text = json.dumps(stamp, sort_keys=True)
    if kind == "dir":
        target = Path(path) / STAMP_FILE
        with open(target, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        return
    import h5py
    import numpy as np

    with h5py.File(path, "a") as fh:
        if STAMP_DATASET in fh:
            del fh[STAMP_DATASET]
        fh.create_dataset(STAMP_DATASET, data=np.frombuffer(text.encode(), dtype=np.uint8))
        fh.attrs["posepipe.stage"] = stamp["stage"]
        fh.attrs["posepipe.version"] = stamp["version"]
        fh.attrs["posepipe.manifest"] = canonical_json(stamp["manifest"])
        fh.attrs["posepipe.key"] = stamp["key"]
        for name, value in (stamp.get("extra") or {}).items():
            fh.attrs[name] = value if not isinstance(value, (dict, list)) else json.dumps(value, sort_keys=True)
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


class Reason(str):
    """One reason an output is not up to date: its text (the str itself, as ``posepipe status``
    and the logs print it), a ``kind`` (one of REASON_KINDS) and the ``subject`` it names (a
    dotted manifest key, an input name or file, "" for the output itself)."""

    kind: str
    subject: str

    def __new__(cls, kind: str, subject: str, text: str) -> Reason:
        if kind not in REASON_KINDS:
            raise ValueError(f"unknown reason kind {kind!r}")
        reason = super().__new__(cls, text)
        reason.kind, reason.subject = kind, subject
        return reason

    def __reduce__(self) -> tuple[type[Reason], tuple[str, str, str]]:  # pickles (plans cross process boundaries)
        return Reason, (self.kind, self.subject, str(self))


REASON_KINDS = ("missing-output", "damaged-output", "other-stage", "stage-version", "new-key", "removed-key",
                "changed-key", "missing-input", "new-input", "removed-input-file", "new-input-file",
                "changed-input-file", "more-changed-files", "unused-input", "key-differs")


def stale_reasons(stamp: dict | None, stage_name: str, version: int, manifest: dict,
                  inputs: dict[str, dict[str, str]], key: str) -> list[Reason]:
    """Why an output with ``stamp`` is not up to date (empty list: it is)."""
    from posepipe.core.manifest import diff_keys, lookup

    if stamp is None:
        return [Reason("missing-output", "", "missing output")]
    if stamp.get("key") == key:
        return []
    reasons = []
    if stamp.get("stage") != stage_name:
        reasons.append(Reason("other-stage", "", f"written by another stage ({stamp.get('stage')})"))
    if stamp.get("version") != version:
        reasons.append(Reason("stage-version", "", f"new stage version ({stamp.get('version')} -> {version})"))
    absent = object()
    old_manifest = stamp.get("manifest", {})
    for k in diff_keys(old_manifest, manifest):
        if lookup(old_manifest, k, absent) is absent:
            reasons.append(Reason("new-key", k,
                                  f"new manifest key {k} (the stage gained it after this output was made)"))
        elif lookup(manifest, k, absent) is absent:
            reasons.append(Reason("removed-key", k, f"manifest key {k} no longer exists"))
        else:
            reasons.append(Reason("changed-key", k, f"changed manifest key {k}"))
    old_inputs = stamp.get("inputs", {})
    for name, files in inputs.items():
        old = old_inputs.get(name)
        if old is None:
            reasons.append(Reason("new-input", name, f"new input {name}"))
            continue
        if old.get("digest") == combine(files):
            continue
        old_files = old.get("files", {})
        changed = sorted(rel for rel in set(files) | set(old_files) if files.get(rel) != old_files.get(rel))
        for rel in changed[:5]:
            label = name if rel == "." else f"{name}/{rel}"
            if rel not in files:
                reasons.append(Reason("removed-input-file", label, f"removed input file {label}"))
            elif rel not in old_files:
                reasons.append(Reason("new-input-file", label, f"new input file {label}"))
            else:
                reasons.append(Reason("changed-input-file", label, f"changed input file {label}"))
        if len(changed) > 5:
            reasons.append(Reason("more-changed-files", name,
                                  f"... and {len(changed) - 5} more changed files in {name}"))
    for name in old_inputs:
        if name not in inputs:
            reasons.append(Reason("unused-input", name, f"input {name} no longer used"))
    return reasons or [Reason("key-differs", "", "cache key differs")]
