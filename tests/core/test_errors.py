"""Recognising a full disk in what a failed computation raised."""

import errno

from posepipe.core.errors import disk_full


def test_an_oserror_of_a_full_disk_names_the_final_file():
    exc = OSError(errno.ENOSPC, "No space left on device", "/w/data/.posepipe-tmp-pascal3d-41/Images/a.jpg")
    assert disk_full(exc) == (True, "/w/data/pascal3d/Images/a.jpg")
    assert disk_full(OSError(errno.EDQUOT, "Disk quota exceeded")) == (True, None)


def test_hdf5s_message_of_a_full_disk_is_recognised_through_the_chain():
    h5 = RuntimeError("Disable slist on flush dest failure failed (file write failed: time = Mon Dec 21 07:10:05 "
                      "2026\n, filename = '/w/.posepipe-tmp-jitter.h5-18039', file descriptor = 4, errno = 28, "
                      "error message = 'No space left on device', buf = 0x55, total write size = 4096)")
    try:
        try:
            raise h5
        except RuntimeError as inner:
            raise ValueError("writing the samples") from inner
    except ValueError as outer:
        assert disk_full(outer) == (True, "/w/jitter.h5")


def test_other_errors_are_not_a_full_disk():
    assert disk_full(OSError(errno.EACCES, "Permission denied", "/w/x.h5")) == (False, None)
    assert disk_full(RuntimeError("errno = 13, error message = 'Permission denied'")) == (False, None)
    assert disk_full(ValueError("bad value")) == (False, None)
