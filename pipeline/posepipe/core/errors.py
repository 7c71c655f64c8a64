"""Typed errors. The CLI turns each into one line ``posepipe: error: ...``.

Exit status: 2 for bad input or usage (:class:`InputError`, :class:`ManifestError`,
:class:`LockError`), 1 for a computation that failed (:class:`ComputeError`).
"""

from __future__ import annotations

import errno
import re

from posepipe.core.files import final_path


class PosepipeError(Exception):
    """Base class of every error posepipe reports to the user as one line."""

    exit_code = 1

    def __init__(self, message: str, *, path: object | None = None, hint: str | None = None):
        self.message = message
        self.path = path
        self.hint = hint
        super().__init__(self.line())

    def line(self) -> str:
        text = f"{self.path}: {self.message}" if self.path is not None else self.message
        if self.hint:
            text += f" ({self.hint})"
        return text


class InputError(PosepipeError):
    """Bad user input: a file that cannot be read, a value out of range, a missing file."""

    exit_code = 2


class ManifestError(InputError):
    """A manifest (TOML file or CLI flag) with an unknown key, a wrong type or a bad value."""


class LockError(InputError):
    """The work directory is locked by another posepipe command."""


class ShapeError(InputError):
    """An array argument with the wrong shape (programming or data error)."""


class ComputeError(PosepipeError):
    """A computation failed (not the user's input)."""

    exit_code = 1


def check_shape(name: str, array, trailing: tuple[int, ...]) -> None:
    """Raise :class:`ShapeError` unless ``array.shape`` ends with ``trailing``.

    ``-1`` in ``trailing`` matches any size.
    """
    shape = tuple(array.shape)
    if len(shape) < len(trailing) or any(
        want not in (-1, got) for want, got in zip(trailing, shape[len(shape) - len(trailing):])
    ):
        want = "(..., " + ", ".join("*" if t == -1 else str(t) for t in trailing) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {shape}")


def did_you_mean(name: object, known, otherwise: str | None = None) -> str | None:
    """The hint for an unknown ``name``: ``did you mean 'X'?`` with the closest of ``known``
    (difflib's ratio >= 0.6), else ``otherwise``."""
    import difflib

    close = difflib.get_close_matches(str(name), [str(k) for k in known], n=1)
    return f"did you mean {close[0]!r}?" if close else otherwise


DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
# HDF5's messages carry the C error inside the text: "... errno = 28, error message = 'No space
# left on device' ..." and "filename = '<path>'"
_H5_ERRNO = re.compile(r"errno = (\d+)")
_H5_FILENAME = re.compile(r"filename = '([^']+)'")


def disk_full(exc: BaseException) -> tuple[bool, str | None]:
    """Whether ``exc`` (or one it was raised from) is a full disk or quota, and the file it was
    writing when it says (a temporary output named as its final file)."""
    seen: BaseException | None = exc
    while seen is not None:
        text = str(seen)
        codes = {int(code) for code in _H5_ERRNO.findall(text)}
        if ((isinstance(seen, OSError) and seen.errno in DISK_FULL_ERRNOS) or codes & set(DISK_FULL_ERRNOS)
                or "No space left on device" in text):
            match = _H5_FILENAME.search(text)  # h5py's OSError has no filename, its text may
            path = getattr(seen, "filename", None) or (match.group(1) if match else None)
            return True, final_path(path) if path else None
        seen = seen.__cause__ or seen.__context__
    return False, None
