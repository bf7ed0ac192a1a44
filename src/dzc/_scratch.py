"""Work arrays reused from one frame to the next by the solve's frame workers (issue 19).

Each frame of a solve passes through several frame-sized arrays (its pixels as read, the
calibrated and defect-corrected float32 copies, the detection frame): 200–300 MB for a 4096² frame.
Allocated afresh, every one of them is new memory the kernel must fault in and zero (numpy's
large arrays are memory-mapped and returned to the system when freed): about 0.1 ms per MB, half
a second of a 16-frame ``dzc solve``'s CPU time.  Inside :meth:`Pool.active`, :func:`empty` hands
out the calling thread's buffer for a role instead, the same one for every frame.

Only code whose arrays do not outlive the frame's work may run inside :meth:`Pool.active` (the
solve's per-frame jobs: the arrays of one frame are dropped before the next frame's are made).
Outside it — every other caller of :func:`dzc.frames.read_frame_data`,
:meth:`dzc.defects.DefectMap.apply`, :func:`dzc.extract.extract` — :func:`empty` is ``np.empty``.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np

_local = threading.local()


class Pool:
    """The buffers of one solve's workers, per thread and role; freed with the pool."""

    def __init__(self):
        self._buffers: dict = {}

    def empty(self, role: str, shape, dtype) -> np.ndarray:
        key = (threading.get_ident(), role)
        buf = self._buffers.get(key)
        shape = tuple(shape)
        dtype = np.dtype(dtype)
        if buf is None or buf.shape != shape or buf.dtype != dtype:
            buf = np.empty(shape, dtype)
            self._buffers[key] = buf   # (one thread per key: no lock needed)
        return buf

    @contextmanager
    def active(self):
        """Let :func:`empty` in this thread hand out this pool's buffers."""
        before = getattr(_local, "pool", None)
        _local.pool = self
        try:
            yield self
        finally:
            _local.pool = before


def copy(role: str, arr, dtype) -> np.ndarray:
    """``arr`` converted to ``dtype`` (unsafe casting, as ``arr.astype(dtype)``) in :func:`empty`'s
    array for ``role``."""
    out = empty(role, np.shape(arr), dtype)
    np.copyto(out, arr, casting="unsafe")
    return out


def empty(role: str, shape, dtype) -> np.ndarray:
    """An uninitialised array: the calling thread's buffer for ``role`` inside :meth:`Pool.active`
    (overwritten by the next call for that role in this thread), else a new one."""
    pool = getattr(_local, "pool", None)
    return np.empty(shape, dtype) if pool is None else pool.empty(role, shape, dtype)
