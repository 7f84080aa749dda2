"""BLAS threads for the fitter: its matrices are small (a few hundred rows), so BLAS threads
only add overhead and, on a busy machine, contention; the fitter runs single-threaded."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import glob
import os


def _openblas_handles():
    import numpy

    libs = []
    base = os.path.dirname(numpy.__file__)
    for pattern in ("../numpy.libs/libscipy_openblas*.so*", "../numpy.libs/libopenblas*.so*"):
        libs += glob.glob(os.path.join(base, pattern))
    out = []
    for path in libs:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for prefix in ("scipy_openblas_", "openblas_", ""):
            get = getattr(lib, f"{prefix}get_num_threads64_", None) or getattr(lib, f"{prefix}get_num_threads", None)
            put = getattr(lib, f"{prefix}set_num_threads64_", None) or getattr(lib, f"{prefix}set_num_threads", None)
            if get is not None and put is not None:
                out.append((get, put))
                break
    return out


@contextlib.contextmanager
def single_threaded_blas():
    """Run the block with one OpenBLAS thread (numpy's bundled OpenBLAS), restoring after."""
    handles = _openblas_handles()
    before = [get() for get, _ in handles]
    for _, put in handles:
        put(1)
    try:
        yield
    finally:
        for (_, put), n in zip(handles, before):
            put(n)


def set_single_threaded_blas() -> None:
    """For a process that only fits (the fitting service)."""
    for _, put in _openblas_handles():
        put(1)
