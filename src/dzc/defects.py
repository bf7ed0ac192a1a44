"""The sensor's defects, found by the turning camera itself (docs/extract.md, "Defect map").

Between the frames of a session the sky moves on the sensor (the instrument turns 45° about its
axis and the Earth turns ~0.08° in 20 s), while hot pixels, warm clusters, dead pixels and hot
columns stay at the same pixel.  A pixel that is an outlier against its frame's background in
most frames of a session is a defect; a column (or row) whose median level is offset in most
frames is a hot (cold) column.  No star can do either: it would have to stay on the same pixel
for half the session.

* :func:`frame_outliers` -- one frame's outlier pixels and column/row offsets (cheap, parallel);
* :func:`build_defect_map` -- the session's :class:`DefectMap` from those;
* :meth:`DefectMap.apply` -- a frame with the defect pixels masked (NaN) and the column/row
  offsets removed, before extraction;
* :func:`load_cached` / :meth:`DefectMap.save_cache` -- one map per instrument in the cache
  (``$DZC_CACHE_DIR/defects/``), so ``dzc watch`` and sessions of too few frames have one from
  the first frame.

Pixel convention: origin 0 at the centre of the first pixel, x = column, y = row.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _scratch
from .errors import DzcError

log = logging.getLogger(__name__)

__all__ = ["FrameOutliers", "DefectMap", "frame_outliers", "build_defect_map", "instrument_key",
           "load_cached", "MIN_FRAMES", "PIXEL_K_SIGMA"]

#: a session map needs at least this many frames (fewer: the instrument's cached map is used)
MIN_FRAMES = 5
#: a pixel is an outlier of a frame beyond this many times the background rms
PIXEL_K_SIGMA = 5.0
#: a defect is an outlier in at least this fraction of the session's frames
FRACTION = 0.5
#: every this many rows (columns) enter a column (row) median (256 samples for 4096 px)
_LINE_STEP = 16
#: a column/row is offset when its session median is beyond this many robust sigmas of all columns'
_LINE_K_SIGMA = 6.0
#: at most this many outlier pixels are kept per frame (a frame beyond it is mostly bright: clouds lit by the Moon)
_CAP = 2_000_000


@dataclass
class FrameOutliers:
    """One frame's candidates for defects (picklable, small)."""

    shape: tuple[int, int]
    index: np.ndarray            # linear pixel indices y * nx + x of the outliers
    excess_adu: np.ndarray       # their data - background (ADU; NaN pixels: -inf)
    column_offset_adu: np.ndarray  # per column: median of data - background
    row_offset_adu: np.ndarray     # per row
    noise_adu: float
    truncated: bool = False
    background_raw: object = None  # the frame's dzc.extract.RawGrid (reused by the extraction after the map)


def frame_outliers(data, *, k_sigma: float = PIXEL_K_SIGMA) -> FrameOutliers:
    """The outlier pixels (beyond ``k_sigma`` times the local rms of the background) and the
    column and row offsets (medians of ``data - background`` over every 16th row / column) of
    one frame."""
    from . import _kernels as K
    from .extract import background_cells, prepare_frame

    arr = prepare_frame(data)
    g = background_cells(arr)
    idx, n = K.outlier_pixels(arr, g.level, g.ycent, g.xcent, g.rms, g.cell, float(k_sigma), float(k_sigma), _CAP)
    H, W = arr.shape
    v = arr.reshape(-1)[idx].astype(np.float64)
    yy, xx = np.divmod(idx, W)
    excess = np.nan_to_num(v - K.bkg_at_points(g.level, g.ycent, g.xcent, yy, xx), nan=-np.inf).astype(np.float32)
    cols = K.column_offsets(arr, g.level, g.ycent, g.xcent, _LINE_STEP)
    rows = K.row_offsets(arr, g.level, g.ycent, g.xcent, _LINE_STEP)
    return FrameOutliers(shape=(H, W), index=idx, excess_adu=excess, column_offset_adu=cols, row_offset_adu=rows,
                         noise_adu=float(g.noise), truncated=bool(n > _CAP), background_raw=g.raw)


@dataclass
class DefectMap:
    """Defects of one sensor: pixels to mask and columns/rows to level.

    ``pixels_x``, ``pixels_y``: the defect pixels (origin 0); ``pixel_kind``: +1 hot (or warm),
    -1 cold/dead.  ``columns`` / ``rows`` with their offsets (ADU, subtracted by :meth:`apply`).
    """

    shape: tuple[int, int]
    pixels_x: np.ndarray
    pixels_y: np.ndarray
    pixel_kind: np.ndarray
    columns: np.ndarray
    column_offset_adu: np.ndarray
    rows: np.ndarray
    row_offset_adu: np.ndarray
    n_frames: int
    source: str = "session"          # session | cache | none
    instrument: str = ""
    extra_mask: np.ndarray | None = field(default=None, repr=False)   # e.g. a user's bad-pixel mask

    @classmethod
    def empty(cls, shape, source: str = "none", instrument: str = "") -> "DefectMap":
        z = np.zeros(0, np.int64)
        return cls(tuple(shape), z, z, np.zeros(0, np.int8), z, np.zeros(0), z, np.zeros(0), 0, source, instrument)

    @property
    def n_pixels(self) -> int:
        return int(self.pixels_x.size)

    def __bool__(self) -> bool:
        return bool(self.n_pixels or self.columns.size or self.rows.size or
                    (self.extra_mask is not None and self.extra_mask.any()))

    def digest(self) -> str:
        """A short hash of what the map changes in a frame (for caches of per-frame work)."""
        h = hashlib.sha1()
        for arr in (self.pixels_x, self.pixels_y, self.columns, np.round(self.column_offset_adu, 3), self.rows,
                    np.round(self.row_offset_adu, 3)):
            h.update(np.ascontiguousarray(arr).tobytes())
        if self.extra_mask is not None:
            h.update(np.packbits(self.extra_mask).tobytes())
        return h.hexdigest()[:16]

    def mask(self) -> np.ndarray:
        """Boolean image (True = defect pixel), shape of the sensor."""
        m = np.zeros(self.shape, bool) if self.extra_mask is None else self.extra_mask.copy()
        m[self.pixels_y, self.pixels_x] = True
        return m

    def apply(self, data, path=None) -> np.ndarray:
        """``data`` as float32 with the defect pixels NaN (no weight in extraction) and the
        columns' and rows' offsets subtracted.  ``data`` itself is not changed."""
        arr = np.asarray(data)
        if arr.shape != tuple(self.shape):
            raise DzcError(f"frame shape {arr.shape[1]} x {arr.shape[0]} differs from the defect map's "
                           f"{self.shape[1]} x {self.shape[0]}", path)
        out = _scratch.copy("defects-applied", arr, np.float32)
        if self.columns.size:
            out[:, self.columns] -= self.column_offset_adu.astype(np.float32)[None, :]
        if self.rows.size:
            out[self.rows, :] -= self.row_offset_adu.astype(np.float32)[:, None]
        if self.extra_mask is not None:
            out[self.extra_mask] = np.nan
        out[self.pixels_y, self.pixels_x] = np.nan
        return out

    def changed_cells(self, cell: int, step: int) -> np.ndarray:
        """The background cells (``cell`` px, sampled every ``step``: dzc.extract.background_cells)
        in which :meth:`apply` changes a sampled pixel (or the pixel after one): (ny, nx) boolean.
        Elsewhere the background grid of a frame is the same before and after the map."""
        from .extract import sampled_pixels

        H, W = self.shape
        rows = sampled_pixels(H, cell, step)
        cols = sampled_pixels(W, cell, step, neighbour=True)
        out = np.zeros(((H + cell - 1) // cell, (W + cell - 1) // cell), bool)
        py, px = self.pixels_y, self.pixels_x
        if self.extra_mask is not None:
            my, mx = np.nonzero(self.extra_mask)
            py, px = np.concatenate([py, my]), np.concatenate([px, mx])
        hit = rows[py] & cols[px]
        out[py[hit] // cell, px[hit] // cell] = True
        c = self.columns[cols[self.columns]]
        out[:, c // cell] = True
        r = self.rows[rows[self.rows]]
        out[r // cell, :] = True
        return out

    def with_mask(self, mask) -> "DefectMap":
        """This map with a user's bad-pixel mask (True = bad) added."""
        m = np.asarray(mask, bool)
        if m.shape != tuple(self.shape):
            raise DzcError(f"bad-pixel mask shape {m.shape[1]} x {m.shape[0]} differs from the frames' "
                           f"{self.shape[1]} x {self.shape[0]}")
        new = DefectMap(**{k: getattr(self, k) for k in self.__dataclass_fields__})
        new.extra_mask = m if self.extra_mask is None else (self.extra_mask | m)
        return new

    def summary(self, max_pixels: int = 20000) -> dict:
        """The ``defects`` block of result.json (docs/result.md)."""
        n = self.n_pixels
        k = min(n, max_pixels)
        return {
            "source": self.source,
            "frames_used": int(self.n_frames),
            "instrument": self.instrument,
            "n_pixels": n,
            "n_hot_pixels": int(np.sum(self.pixel_kind > 0)),
            "n_cold_pixels": int(np.sum(self.pixel_kind < 0)),
            "n_user_mask_pixels": 0 if self.extra_mask is None else int(self.extra_mask.sum()),
            "pixel_origin": 0,
            "pixels_xy": np.column_stack([self.pixels_x[:k], self.pixels_y[:k]]).tolist(),
            "pixels_listed": k,
            "columns": [{"x": int(c), "offset_adu": round(float(o), 2)} for c, o in zip(self.columns, self.column_offset_adu)],
            "rows": [{"y": int(r), "offset_adu": round(float(o), 2)} for r, o in zip(self.rows, self.row_offset_adu)],
        }

    # ------------------------------------------------------------------ cache
    def to_json(self) -> dict:
        return {"format": "dzc-defect-map-1", "shape": list(self.shape), "n_frames": int(self.n_frames),
                "instrument": self.instrument, "pixels_x": self.pixels_x.tolist(), "pixels_y": self.pixels_y.tolist(),
                "pixel_kind": self.pixel_kind.tolist(), "columns": self.columns.tolist(),
                "column_offset_adu": self.column_offset_adu.tolist(), "rows": self.rows.tolist(),
                "row_offset_adu": self.row_offset_adu.tolist()}

    @classmethod
    def from_json(cls, d: dict, source: str = "cache") -> "DefectMap":
        if d.get("format") != "dzc-defect-map-1":
            raise DzcError("not a dzc defect map")
        a = lambda k, t: np.asarray(d[k], t)  # noqa: E731
        return cls(tuple(int(v) for v in d["shape"]), a("pixels_x", np.int64), a("pixels_y", np.int64),
                   a("pixel_kind", np.int8), a("columns", np.int64), a("column_offset_adu", float),
                   a("rows", np.int64), a("row_offset_adu", float), int(d["n_frames"]), source, d.get("instrument", ""))

    def save_cache(self) -> Path | None:
        """Keep this map as the instrument's (written atomically; a cache problem is only logged)."""
        from ._io import OutputError, atomic_open

        if not self.instrument or self.source != "session":
            return None
        path = cache_path(self.instrument)
        try:
            with atomic_open(path, "w", mkdir=True, encoding="utf-8") as fh:
                json.dump(self.to_json(), fh)
        except (OSError, OutputError) as exc:   # a full or read-only cache: no cache, no error
            log.info("defect map cache not written (%s)", exc)
            return None
        return path


def build_defect_map(outliers: list[FrameOutliers], *, instrument: str = "", fraction: float = FRACTION) -> DefectMap:
    """The session's defect map from its frames' :class:`FrameOutliers` (at least
    :data:`MIN_FRAMES`; all of one sensor shape).

    A pixel is a defect when it is an outlier in at least ``max(3, fraction * n)`` frames, hot
    or cold by its majority; a column (row) is offset when the median over the frames of its
    offset is beyond 6 robust sigmas of all columns' (rows') medians.
    """
    n = len(outliers)
    if n < MIN_FRAMES:
        raise DzcError(f"a defect map needs at least {MIN_FRAMES} frames, got {n}")
    shape = outliers[0].shape
    if any(o.shape != shape for o in outliers):
        raise DzcError("the frames of a defect map must have one sensor shape")
    need = max(3, int(math.ceil(fraction * n)))
    idx = np.concatenate([o.index for o in outliers])
    exc = np.concatenate([o.excess_adu for o in outliers]).astype(np.float64)
    uniq, inv, counts = np.unique(idx, return_inverse=True, return_counts=True)
    hit = counts >= need
    vote = np.bincount(inv, weights=np.sign(exc), minlength=uniq.size)
    # a typical excess per pixel (the mean of the clipped-to-finite values) for the column test below
    fin = np.isfinite(exc)
    mean_exc = np.bincount(inv[fin], weights=exc[fin], minlength=uniq.size) / np.maximum(
        np.bincount(inv[fin], minlength=uniq.size), 1)
    lin = uniq[hit]
    kind = np.where(vote[hit] >= 0, 1, -1).astype(np.int8)
    mean_exc = mean_exc[hit]
    py, px = np.divmod(lin, shape[1])
    noise = float(np.median([o.noise_adu for o in outliers]))

    def offset_lines(key):
        m = np.nanmedian(np.stack([getattr(o, key) for o in outliers]), axis=0)
        ok = np.isfinite(m)
        if ok.sum() < 8:
            return np.zeros(0, np.int64), np.zeros(0)
        med = float(np.median(m[ok]))
        s = 1.4826 * float(np.median(np.abs(m[ok] - med)))
        # the median of ~H/8 samples has an error of ~1.25 rms / sqrt(H/8); never below that
        floor = 1.25 * noise / math.sqrt(max(1, len(m) // _LINE_STEP))
        lim = _LINE_K_SIGMA * max(s, floor)
        bad = np.flatnonzero(ok & (np.abs(m - med) > lim))
        return bad.astype(np.int64), (m[bad] - med)

    cols, coff = offset_lines("column_offset_adu")
    rows, roff = offset_lines("row_offset_adu")
    # a pixel of an offset column or row is a defect of its own only if it stands out of the column
    resid = mean_exc.copy()
    if cols.size:
        lut = np.zeros(shape[1]); lut[cols] = coff
        resid -= lut[px]
    if rows.size:
        lut = np.zeros(shape[0]); lut[rows] = roff
        resid -= lut[py]
    own = (kind < 0) | (np.abs(resid) > PIXEL_K_SIGMA * noise)
    px, py, kind = px[own], py[own], kind[own]
    dm = DefectMap(shape=tuple(shape), pixels_x=px.astype(np.int64), pixels_y=py.astype(np.int64), pixel_kind=kind,
                   columns=cols, column_offset_adu=coff, rows=rows, row_offset_adu=roff, n_frames=n,
                   source="session", instrument=instrument)
    log.debug("defect map: %d pixels, %d columns, %d rows from %d frames", dm.n_pixels, cols.size, rows.size, n)
    return dm


# ---------------------------------------------------------------------------- instrument cache
def instrument_key(info) -> str:
    """An instrument's identity for the cache: camera and detector names from the header
    (``INSTRUME``, ``DETECTOR``, ``CAMERA``, ``SERIALNO`` where present), the sensor size, pixel
    size and focal length."""
    hdr = getattr(info, "header", None)
    names = []
    for k in ("INSTRUME", "DETECTOR", "CAMERA", "SERIALNO", "CCD-SN"):
        v = hdr.get(k) if hdr is not None else None
        if v not in (None, ""):
            names.append(str(v).strip())
    base = "_".join(names) or "camera"
    geo = f"{info.naxis1}x{info.naxis2}_{info.pixel_size_x_um:g}um_{info.focal_length_mm:g}mm"
    return re.sub(r"[^A-Za-z0-9._-]+", "-", f"{base}_{geo}")[:120]


def cache_path(instrument: str) -> Path:
    """Where the instrument's map is kept: ``$DZC_DEFECTS_DIR``, else ``$DZC_CACHE_DIR/defects``
    (default ``~/.cache/dzc/defects``)."""
    import os

    from .catalog import cache_dir

    h = hashlib.sha1(instrument.encode()).hexdigest()[:8]
    base = os.environ.get("DZC_DEFECTS_DIR")
    return (Path(base) if base else cache_dir() / "defects") / f"{instrument}-{h}.json"


def load_cached(instrument: str, shape) -> DefectMap | None:
    """The instrument's cached defect map, or None (none yet, unreadable, or another shape)."""
    path = cache_path(instrument)
    try:
        dm = DefectMap.from_json(json.loads(path.read_text(encoding="utf-8")), source="cache")
    except (OSError, ValueError, KeyError, TypeError, DzcError):
        return None
    if tuple(dm.shape) != tuple(shape):
        return None
    return dm
