"""Operating-system errors of a run's outputs: one message naming the path, and no crash of HDF5 afterwards.

Contract: :func:`write_error` turns what a failed write raised (an ``OSError``, or the
``RuntimeError``/``OSError`` h5py raises for "file write failed ... errno = 28") into a
:class:`WriteError`, an ``OSError`` whose one-line text names the file and the reason
("No space left on device", "File too large", "Permission denied").
:func:`require_writable` checks a folder before a run does any work.

Why the HDF5 part: once a write to an open HDF5 file has failed, the HDF5 library can
neither flush nor close that file; every later attempt (``close()``, the garbage
collection of its datasets, HDF5's own clean-up at interpreter exit) fails again, with a
traceback each time, and the clean-up at exit ends in a segmentation fault (seen under
``ulimit -f``: rc 139). So a broken file is never touched again: :func:`abandon` keeps
its h5py objects alive (no deallocation, no traceback) and registers an exit hook that
ends the process with :func:`os._exit` after flushing Python's streams and logs, before
HDF5's clean-up can run. The files are left as the last successful flush wrote them.
"""

from __future__ import annotations

import atexit
import errno as _errno
import logging
import os
import re
import sys
import tempfile
from pathlib import Path

__all__ = ["WriteError", "write_error", "require_writable", "abandon", "hdf5_abandoned", "exit_now",
           "install_quiet_hook"]

log = logging.getLogger(__name__)

#: h5py objects of files whose writes failed, kept alive on purpose (see the module docstring).
_ABANDONED = []
_EXIT_CODE = [1]
_HOOKED = [False]

_H5_ERRNO = re.compile(r"errno = (\d+)")
_H5_MESSAGE = re.compile(r"error message = '([^']*)'")


class WriteError(OSError):
    """A run's output could not be written: ``str()`` is one line naming the path and the reason.

    Attributes
    ----------
    path : pathlib.Path
        The file or folder that could not be written.
    reason : str
        What the operating system said ("No space left on device", ...).
    outcome : str
        What became of the run's outputs, set by the Recorder once it has closed them
        ("the overwrite was discarded; the previous run in out/tp is unchanged").
    """

    def __init__(self, path, reason, errno=None):
        super().__init__(errno, reason)
        self.path = Path(path)
        self.filename = str(path)
        self.reason = str(reason)
        self.outcome = ""

    def __str__(self):
        text = f"cannot write {self.path}: {self.reason}"
        if self.errno in (_errno.ENOSPC, _errno.EFBIG, _errno.EDQUOT):
            text += " (free some space, or raise the file-size limit, then run again)"
        return text + (f"; {self.outcome}" if self.outcome else "")


def write_error(exc, path):
    """The :class:`WriteError` for ``exc`` raised while writing ``path``, or None if ``exc`` is not an I/O failure.

    An ``OSError`` is one; h5py's ``RuntimeError`` is one when its text is HDF5's "write
    failed" report (errno and message are taken from it).
    """
    if isinstance(exc, WriteError):
        return exc
    if isinstance(exc, OSError) and not _is_h5_text(str(exc)):
        code = exc.errno
        reason = exc.strerror or str(exc)
        where = exc.filename if exc.filename else path
        return WriteError(where, reason, code)
    text = str(exc)
    if isinstance(exc, (OSError, RuntimeError)) and _is_h5_text(text):
        m = _H5_ERRNO.search(text)
        code = int(m.group(1)) if m else None
        m2 = _H5_MESSAGE.search(text)
        reason = m2.group(1) if m2 else (os.strerror(code) if code else "HDF5 write failed")
        return WriteError(path, reason, code)
    return None


def _is_h5_text(text):
    return "write failed" in text or "Unable to flush" in text or "Can't write data" in text


def require_writable(folder):
    """Check that files can be created in ``folder`` (or in its nearest existing parent, where it would be made).

    Creates and removes one empty temporary file; raises :class:`WriteError` naming the
    folder (read-only file system, no permission, a path under ``/sys`` or ``/proc``).
    """
    folder = Path(folder)
    probe = folder
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise WriteError(probe, "not a directory", _errno.ENOTDIR)
    try:
        fd, name = tempfile.mkstemp(prefix=".idem_yade_write_test_", dir=probe)
    except OSError as exc:
        raise WriteError(probe, exc.strerror or str(exc), exc.errno) from None
    os.close(fd)
    os.unlink(name)
    return folder


def abandon(*objects, exit_code=1):
    """Never touch these h5py objects again (their file's writes failed); end the process past HDF5's clean-up.

    The objects are kept alive; at interpreter exit, :func:`exit_now` ends the process
    with ``exit_code`` (or the code the CLI sets) before HDF5 could crash it.
    """
    _ABANDONED.extend(o for o in objects if o is not None)
    if not _HOOKED[0]:
        _HOOKED[0] = True
        _EXIT_CODE[0] = int(exit_code)
        atexit.register(_at_exit)
    log.debug("abandoned %d h5py objects after a failed write", len(objects))


def hdf5_abandoned():
    """Whether a file was abandoned (the process must then end through :func:`exit_now`)."""
    return bool(_ABANDONED)


def exit_now(code):
    """Flush Python's streams and logs and end the process with ``code`` at once (no HDF5 clean-up)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    logging.shutdown()
    os._exit(int(code))


_previous_hook = [None]


def _quiet_h5py_dealloc(unraisable):
    """Drop h5py's "Exception ignored in ObjectID.__dealloc__" reports of a failed write (a few hundred lines).

    The write's own exception still reaches the caller and becomes one :class:`WriteError`.
    """
    text = str(unraisable.exc_value)
    if isinstance(unraisable.exc_value, (OSError, RuntimeError)) and (
            "write failed" in text or "slist already enabled" in text):
        return
    _previous_hook[0](unraisable)


def _is_dealloc_report(exc_type, value, tb):
    text = str(value)
    if not (isinstance(value, (OSError, RuntimeError)) and ("write failed" in text or "slist already" in text)):
        return False
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and tb.tb_frame.f_code.co_name.endswith("__dealloc__")


def _quiet_excepthook(exc_type, value, tb):
    """Cython prints an exception of ``__dealloc__`` through ``sys.excepthook`` first: drop h5py's of a failed write."""
    if _is_dealloc_report(exc_type, value, tb):
        return
    _previous_excepthook[0](exc_type, value, tb)


_previous_excepthook = [None]


def install_quiet_hook():
    """Install :func:`_quiet_h5py_dealloc` over ``sys.unraisablehook`` and ``sys.excepthook`` (once).

    Only the reports of h5py objects freed after a failed write are dropped; the
    previous hooks get everything else.
    """
    if sys.unraisablehook is not _quiet_h5py_dealloc:
        _previous_hook[0] = sys.unraisablehook
        sys.unraisablehook = _quiet_h5py_dealloc
    if sys.excepthook is not _quiet_excepthook:
        _previous_excepthook[0] = sys.excepthook
        sys.excepthook = _quiet_excepthook


def _at_exit():
    if _ABANDONED:
        exit_now(_EXIT_CODE[0])
