"""User calibration data: master bias, dark and flat, bad-pixel mask (``docs/calib.md``).

Two halves:

* **building** (:func:`build_calibration`, used by ``dzc calib build``): raw bias, dark, flat
  (and flat-dark) frames are combined per pixel with iterative sigma clipping (centre: median,
  scale: MAD-σ, so one cosmic ray among a few frames is rejected), processed in row blocks so
  4096² × 20 frames need a few hundred MB at most.  The result is ``master_bias.fits``,
  ``master_dark.fits`` (ADU, its ``EXPTIME`` in the header), ``master_flat.fits`` (median 1),
  ``bad_pixels.fits`` (uint8, 1 = bad) and ``calib.json`` (what was combined, how, and the
  bad-pixel counts by kind).
* **applying** (:class:`Calibration`, used by the solver): ``Calibration.load(...)`` /
  :func:`load_dir` read the masters, ``apply(data, exptime_s)`` returns
  ``((raw − bias − dark·scale) / flat, bad_mask)`` as float32 / bool arrays.

The dark model: dark signal ∝ exposure time, bias separate.  With a master bias the master dark
is stored bias-subtracted (``BIASSUB = T``) and scaled by ``t / EXPTIME``; without one it holds
the bias too (``BIASSUB = F``) and is used as it is when the exposure times agree, scaled (with a
warning: the bias gets scaled as well) when they do not.
"""
from __future__ import annotations

import json
import logging
import math
import warnings
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

import numpy as np
from astropy.io import fits

from .errors import DzcError, FrameError
from .frames import image_header

log = logging.getLogger("dzc.calib")

#: file names written by ``dzc calib build`` and picked up by :func:`load_dir`
FILE_BIAS = "master_bias.fits"
FILE_DARK = "master_dark.fits"
FILE_FLAT = "master_flat.fits"
FILE_BAD = "bad_pixels.fits"
FILE_SUMMARY = "calib.json"
MASTER_FILES = {"bias": FILE_BIAS, "dark": FILE_DARK, "flat": FILE_FLAT, "bad_pixels": FILE_BAD}

#: file name endings accepted as calibration frames in a folder
CALIB_SUFFIXES = (".fits", ".fit", ".fts", ".fits.fz", ".fit.fz", ".fts.fz")

#: kinds of bad pixels counted in calib.json (a pixel may be of several kinds)
BAD_KINDS = ("hot", "ceiling", "flat_low", "flat_high", "unstable", "non_finite")

#: exposure times that agree to this (relative) are "the same" (no scaling of the dark)
_EXPTIME_RTOL = 1e-3


# --------------------------------------------------------------------------- options

@dataclass(frozen=True)
class BuildOptions:
    """How masters are combined and bad pixels found (defaults are those of ``dzc calib build``)."""

    sigma: float = 3.0              #: clipping threshold, in MAD-σ about the per-pixel median
    maxiters: int = 5               #: clipping iterations (stops earlier when nothing changes)
    combine: str = "mean"           #: "mean" or "median" of the values kept after clipping
    hot_sigma: float = 5.0          #: hot: master dark > local median + this · MAD-σ (and ≥ 1 ADU)
    unstable_sigma: float = 5.0     #: unstable: log(scatter / local median) > this · its MAD-σ (and scatter > 2× median)
    flat_low: float = 0.5           #: flat response below this fraction of the local median: bad
    flat_high: float = 1.5          #: ... above this fraction: bad
    local_box_px: int = 32          #: box size of the local median (dark and flat)
    saturation_adu: float | None = None  #: ADC ceiling (default: SATURATE, else the integer type's maximum)
    block_mb: float = 64.0          #: size of one row block of the frame stack (MB)

    def check(self) -> None:
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise DzcError(f"sigma = {self.sigma:g}: must be > 0")
        if self.maxiters < 1:
            raise DzcError(f"maxiters = {self.maxiters}: must be >= 1")
        if self.combine not in ("mean", "median"):
            raise DzcError(f"combine = {self.combine!r}: must be 'mean' or 'median'")
        for name in ("hot_sigma", "unstable_sigma"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise DzcError(f"{name} = {v:g}: must be > 0")
        if not (0 <= self.flat_low < 1 < self.flat_high):
            raise DzcError(f"flat limits {self.flat_low:g}, {self.flat_high:g}: need 0 <= low < 1 < high")
        if self.local_box_px < 3:
            raise DzcError(f"local box {self.local_box_px} px: must be >= 3")
        if self.saturation_adu is not None and not (self.saturation_adu > 0):
            raise DzcError(f"saturation = {self.saturation_adu:g} ADU: must be > 0")

    def clipping(self) -> dict:
        return {"method": f"iterative sigma clipping per pixel, then the {self.combine} of the kept values",
                "sigma": self.sigma, "maxiters": self.maxiters, "centre": "median", "scale": "MAD-sigma",
                "combine": self.combine, "min_frames_for_clipping": 3}


# --------------------------------------------------------------------------- reading

def _msg(exc) -> str:
    return " ".join(str(exc).split())[:120]


def _image_hdu_index(hdul, path) -> int:
    """Index of the first image HDU with data.  Unlike :func:`dzc.frames.image_hdu_index` the
    primary HDU counts only when it is a standard one (a file with ``SIMPLE = F`` holds no
    image here)."""
    for i, hdu in enumerate(hdul):
        if isinstance(hdu, (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU)) and hdu.header.get("NAXIS", 0) > 0:
            return i
    raise FrameError("no image: neither the primary HDU nor an image extension holds data", path)


def _open_fits(path) -> fits.HDUList:
    path = Path(path)
    if not path.exists():
        raise FrameError("file not found", path)
    if path.is_dir():
        raise FrameError("is a folder, not a FITS file", path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # truncation etc. become one-line errors when the data are read
            hdul = fits.open(path, memmap=False, lazy_load_hdus=True)
            _ = hdul[0].header  # force the primary header (garbage files fail here)
        return hdul
    except (OSError, ValueError, TypeError, IndexError) as exc:
        raise FrameError(f"not a readable FITS file ({_msg(exc)})", path) from None


class _Frame:
    """One calibration frame opened for reading row blocks (``rows(r0, r1)`` → float32, scaled).

    Row blocks come from ``hdu.section``: only those rows are read (uncompressed) or those tiles
    decompressed (``.fits.fz``), so a stack of 20 large frames never sits in memory whole."""

    def __init__(self, path, role: str, saturation_adu: float | None = None):
        self.path = Path(path)
        self.role = role
        self._hdul = _open_fits(self.path)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                idx = _image_hdu_index(self._hdul, self.path)
            self._hdu = self._hdul[idx]
            hdr = self._hdu.header
            naxis = hdr.get("NAXIS", 0)
            if naxis != 2:
                raise FrameError(f"image must be 2-D, has NAXIS = {naxis}", self.path)
            self.shape = (int(hdr["NAXIS2"]), int(hdr["NAXIS1"]))
            if min(self.shape) < 1:
                raise FrameError(f"image is {self.shape[1]} x {self.shape[0]} pixels: empty", self.path)
            self.header = image_header(self._hdul, idx)
        except FrameError:
            self._hdul.close()
            raise
        except (OSError, ValueError, TypeError, KeyError) as exc:
            self._hdul.close()
            raise FrameError(f"damaged FITS file ({_msg(exc)})", self.path) from None
        self.exptime_s = self._exptime()
        self.ceiling_adu = self._ceiling(saturation_adu)

    @property
    def name(self) -> str:
        return self.path.name

    def _exptime(self) -> float | None:
        for key in ("EXPTIME", "EXPOSURE"):
            v = self.header.get(key)
            if v is None or isinstance(v, bool):
                continue
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise FrameError(f"header keyword {key} = {self.header[key]!r} is not a number", self.path) from None
            if not math.isfinite(v) or v < 0:
                raise FrameError(f"header keyword {key} = {v:g} is out of range (>= 0)", self.path)
            return v
        return None

    def _ceiling(self, override: float | None) -> float | None:
        if override is not None:
            return float(override)
        v = self.header.get("SATURATE")
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
            return float(v)
        bitpix = int(self.header.get("BITPIX", -32))
        if bitpix <= 0:
            return None  # floating point: no ADC ceiling known
        bzero = float(self.header.get("BZERO", 0.0))
        bscale = float(self.header.get("BSCALE", 1.0))
        if bitpix == 8:
            return 255.0 * bscale + bzero
        return (2.0 ** (bitpix - 1) - 1.0) * bscale + bzero

    def rows(self, r0: int, r1: int) -> np.ndarray:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                block = self._hdu.section[r0:r1]
        except (OSError, ValueError, TypeError, IndexError, EOFError) as exc:
            raise FrameError(f"cannot read the image data (file truncated or damaged? {_msg(exc)})", self.path) from None
        if block.shape != (r1 - r0, self.shape[1]):
            raise FrameError(f"cannot read the image data (rows {r0}..{r1 - 1}: file truncated?)", self.path)
        return np.asarray(block, dtype=np.float32)

    def close(self) -> None:
        self._hdul.close()


def read_image(path, role: str = "image") -> tuple[np.ndarray, fits.Header]:
    """A 2-D FITS image as float32 (BZERO/BSCALE applied) and its header; one-line
    :class:`FrameError` naming the file for a missing, unreadable or not 2-D file."""
    f = _Frame(path, role)
    try:
        return f.rows(0, f.shape[0]), f.header
    finally:
        f.close()


def list_calib_files(folder, role: str = "calibration") -> list[Path]:
    """The FITS files of a folder (sorted by name; hidden files ignored)."""
    p = Path(folder)
    if not p.exists():
        raise DzcError(f"folder of the {role} frames not found", p)
    if not p.is_dir():
        raise DzcError(f"not a folder (--{role.replace(' ', '-')}s expects a folder of {role} frames)", p)
    found = sorted(q for q in p.iterdir() if q.is_file() and not q.name.startswith(".")
                   and q.name.lower().endswith(CALIB_SUFFIXES))
    if not found:
        raise DzcError(f"no {role} frames (*.fits, *.fit, *.fts, *.fits.fz) in this folder", p)
    return found


# --------------------------------------------------------------------------- combining

@dataclass
class Combined:
    """A master made of several frames."""

    data: np.ndarray                 #: float32 master
    files: list[Path]
    exptimes_s: list[float | None]
    clipped_fraction: float          #: fraction of all values rejected by the clipping
    scatter: np.ndarray | None = None     #: per-pixel scatter between frames (min/max rejected std)
    ceiling_count: np.ndarray | None = None  #: per pixel: in how many frames it was at the ADC ceiling
    levels: list[float] | None = None  #: per-frame normalisation levels (flats)


def _check_same_shape(frames: Sequence[_Frame], ref_shape=None, ref_name=None) -> tuple[int, int]:
    shape = ref_shape if ref_shape is not None else frames[0].shape
    ref = ref_name if ref_name is not None else frames[0].name
    for f in frames:
        if f.shape != shape:
            raise FrameError(f"image is {f.shape[1]} x {f.shape[0]} px but {ref} is {shape[1]} x {shape[0]} px: "
                             "all calibration frames must have the sensor's size", f.path)
    return shape


def _read_block(frames: Sequence[_Frame], r0: int, r1: int, stack: np.ndarray, offsets, levels,
                ceiling: np.ndarray | None) -> None:
    """Rows ``r0:r1`` of every frame into ``stack`` (minus ``offsets[i]``, divided by
    ``levels[i]`` when given), counting the pixels at each frame's ADC ceiling into ``ceiling``."""
    for i, f in enumerate(frames):
        blk = f.rows(r0, r1)
        if ceiling is not None and f.ceiling_adu is not None:
            ceiling[r0:r1] += blk >= np.float32(f.ceiling_adu - 0.5)
        if offsets is not None and offsets[i] is not None:
            blk -= offsets[i][r0:r1]
        if levels is not None:
            blk *= np.float32(1.0 / levels[i])
        stack[i] = blk


def _sigma_clipped(stack: np.ndarray, opts: BuildOptions) -> np.ndarray:
    """The values of the stack kept by the clipping along the frame axis (rejected ones NaN),
    in a new array; with fewer than 3 frames the stack itself (nothing clipped)."""
    if len(stack) < 3:
        return stack
    from astropy.stats import sigma_clip

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NaN inputs are "clipped" with a warning; fine
        return sigma_clip(stack, sigma=opts.sigma, maxiters=opts.maxiters, cenfunc="median",
                          stdfunc="mad_std", axis=0, masked=False, copy=True)


def _combine_kept(kept: np.ndarray, combine: str, out: np.ndarray) -> None:
    """The mean (or median) of the kept values per pixel into ``out``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN pixels stay NaN
        if combine == "median":
            out[...] = np.nanmedian(kept, axis=0)
        else:
            out[...] = np.nanmean(kept, axis=0)


def _scatter_without_extremes(stack: np.ndarray, master_rows: np.ndarray, out: np.ndarray) -> None:
    """Per pixel the standard deviation between the frames after dropping the lowest and the
    highest value (only the highest with 3 frames), into ``out``.  Overwrites ``stack``."""
    n = len(stack)
    d = stack
    d -= master_rows
    dmax = d.max(axis=0)
    dmin = d.min(axis=0)
    s1 = d.sum(axis=0)
    d *= d
    s2 = d.sum(axis=0)
    if n >= 4:
        m = n - 2
        s1 -= dmax + dmin
        s2 -= dmax * dmax + dmin * dmin
    else:
        m = n - 1
        s1 -= dmax
        s2 -= dmax * dmax
    var = (s2 - s1 * s1 / m) / (m - 1)
    np.sqrt(np.maximum(var, 0.0), out=out)


def combine_frames(frames: Sequence[_Frame], opts: BuildOptions, *,
                   offsets: Sequence[np.ndarray | None] | None = None,
                   levels: Sequence[float] | None = None,
                   want_scatter: bool = False, progress: Callable[[int, int], None] | None = None) -> Combined:
    """Per-pixel sigma-clipped combination of frames, in row blocks.

    Each frame (minus ``offsets[i]``, divided by ``levels[i]`` when given) is stacked block by
    block; ``astropy.stats.sigma_clip`` (centre median, scale MAD-σ, ``opts.sigma``,
    ``opts.maxiters``) rejects outliers along the frame axis; the mean (or median) of the kept
    values is the master.  With fewer than 3 frames nothing is clipped.  ``want_scatter`` adds
    the per-pixel standard deviation between frames after dropping each pixel's lowest and
    highest value (only the highest with 3 frames), which a single cosmic ray does not inflate
    but a pixel jumping between levels does.
    """
    n = len(frames)
    ny, nx = _check_same_shape(frames)
    rows = int(max(1, min(ny, opts.block_mb * 1e6 / (4.0 * n * nx * 4.0))))  # ~4 copies of the stack
    master = np.empty((ny, nx), np.float32)
    scatter = np.empty((ny, nx), np.float32) if (want_scatter and n >= 3) else None
    ceiling = np.zeros((ny, nx), np.uint16) if any(f.ceiling_adu is not None for f in frames) else None
    n_clipped = 0
    n_values = 0
    stack = None
    for r0 in range(0, ny, rows):
        r1 = min(ny, r0 + rows)
        if stack is None or stack.shape[1] != r1 - r0:
            stack = np.empty((n, r1 - r0, nx), np.float32)
        _read_block(frames, r0, r1, stack, offsets, levels, ceiling)
        finite_before = int(np.count_nonzero(np.isfinite(stack)))
        kept = _sigma_clipped(stack, opts)
        if n >= 3:
            n_clipped += finite_before - int(np.count_nonzero(np.isfinite(kept)))
        _combine_kept(kept, opts.combine, master[r0:r1])
        del kept
        n_values += finite_before
        if scatter is not None:
            _scatter_without_extremes(stack, master[r0:r1], scatter[r0:r1])
        if progress is not None:
            progress(r1, ny)
    return Combined(data=master, files=[f.path for f in frames], exptimes_s=[f.exptime_s for f in frames],
                    clipped_fraction=(n_clipped / n_values) if n_values else 0.0, scatter=scatter,
                    ceiling_count=ceiling, levels=list(levels) if levels is not None else None)


# --------------------------------------------------------------------------- robust statistics

def _mad_sigma(values: np.ndarray) -> float:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return 0.0
    med = np.median(v)
    return float(1.482602218505602 * np.median(np.abs(v - med)))


def _subsample(img: np.ndarray, target: int = 1_000_000) -> np.ndarray:
    step = max(1, int(math.sqrt(img.size / target)))
    return img[::step, ::step]


def local_median(img: np.ndarray, box: int = 32) -> np.ndarray:
    """A smooth local median of an image: medians of ``box`` × ``box`` blocks, interpolated
    bilinearly between the block centres (non-finite pixels take the global median)."""
    ny, nx = img.shape
    a = np.asarray(img, np.float32)
    bad = ~np.isfinite(a)
    if bad.any():
        a = a.copy()
        a[bad] = np.median(a[~bad]) if (~bad).any() else 0.0
    by, bx = min(box, ny), min(box, nx)
    nby, nbx = -(-ny // by), -(-nx // bx)
    pad = ((0, nby * by - ny), (0, nbx * bx - nx))
    if pad[0][1] or pad[1][1]:
        a = np.pad(a, pad, mode="symmetric")
    coarse = np.median(a.reshape(nby, by, nbx, bx).transpose(0, 2, 1, 3).reshape(nby, nbx, by * bx), axis=-1)
    # block centres, the last block's centre being that of its real (unpadded) pixels
    cy = np.minimum(np.arange(nby) * by + (by - 1) / 2.0, (np.arange(nby) * by + ny - 1) / 2.0)
    cx = np.minimum(np.arange(nbx) * bx + (bx - 1) / 2.0, (np.arange(nbx) * bx + nx - 1) / 2.0)
    xs = np.arange(nx, dtype=np.float64)
    along_x = np.empty((nby, nx), np.float32)
    for j in range(nby):
        along_x[j] = np.interp(xs, cx, coarse[j])
    if nby == 1:
        return np.broadcast_to(along_x[0], (ny, nx)).astype(np.float32)
    ys = np.arange(ny, dtype=np.float64)
    pos = np.interp(ys, cy, np.arange(nby, dtype=np.float64))
    i0 = np.minimum(np.floor(pos).astype(int), nby - 2)
    w = (pos - i0).astype(np.float32)[:, None]
    out = along_x[i0] * (1.0 - w)
    out += along_x[i0 + 1] * w
    return out


# --------------------------------------------------------------------------- applying

def _shape_text(shape) -> str:
    return f"{shape[1]} x {shape[0]} px"


@dataclass(eq=False)
class Calibration:
    """Calibration data of one sensor, ready to apply to frames.

    ``dark`` is the dark signal in ADU for ``dark_exptime_s``; without bias when
    ``dark_includes_bias`` is false (then ``bias`` is subtracted separately), with the bias
    when it is true.  ``flat`` has median 1.  ``bad_pixels`` is a bool mask (True = bad).
    Build it with :meth:`load` or :func:`load_dir`; :meth:`apply` calibrates a frame.
    """

    dark: np.ndarray | None = None
    dark_exptime_s: float | None = None
    dark_includes_bias: bool = True
    flat: np.ndarray | None = None
    bad_pixels: np.ndarray | None = None
    bias: np.ndarray | None = None
    paths: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    _prepared: bool = field(default=False, init=False, repr=False)

    # ---- loading

    @classmethod
    def load(cls, dark=None, flat=None, bad_pixels=None, bias=None) -> "Calibration":
        """Read master files (paths; each optional).  One-line :class:`FrameError` naming the file
        for a missing, unreadable or not 2-D file, a master dark without a positive EXPTIME, or
        files of different sizes."""
        cal = cls()
        shape, ref = None, None

        def _read(p, role):
            nonlocal shape, ref
            data, hdr = read_image(p, role)
            if shape is not None and data.shape != shape:
                raise FrameError(f"is {_shape_text(data.shape)} but {ref} is {_shape_text(shape)}: "
                                 "calibration files must have the sensor's size", p)
            shape, ref = data.shape, Path(p).name
            cal.paths[role] = Path(p)
            return data, hdr

        if bias is not None:
            cal.bias, _ = _read(bias, "bias")
        if dark is not None:
            d, hdr = _read(dark, "dark")
            t = hdr.get("EXPTIME")
            if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0:
                raise FrameError(f"master dark needs a positive EXPTIME (s) in its header, has {t!r}", dark)
            cal.dark_exptime_s = float(t)
            subtracted = bool(hdr.get("BIASSUB", False))
            if subtracted:
                cal.dark_includes_bias = False
                if cal.bias is None:
                    cal.notes.append(f"{Path(dark).name} is bias-subtracted (BIASSUB = T) but no master bias is "
                                     "given: the bias level stays in the frames")
            elif cal.bias is not None:
                d -= cal.bias
                cal.dark_includes_bias = False
                cal.notes.append(f"{Path(dark).name} includes the bias (BIASSUB = F): the master bias was subtracted from it")
            else:
                cal.dark_includes_bias = True
            cal.dark = d
        if flat is not None:
            cal.flat, _ = _read(flat, "flat")
        if bad_pixels is not None:
            m, _ = _read(bad_pixels, "bad_pixels")
            cal.bad_pixels = ~(m == 0)   # NaN counts as bad
        cal._prepare()
        return cal

    @classmethod
    def load_dir(cls, calib_dir) -> "Calibration":
        return load_dir(calib_dir)

    def _prepare(self) -> None:
        """Precompute 1/flat and the bad mask; sanitise non-finite calibration pixels."""
        self._offset_cache: dict = {}
        self._warned: set = set()
        shape = self.shape
        bad = None if shape is None else np.zeros(shape, bool)
        if self.bad_pixels is not None:
            bad |= np.asarray(self.bad_pixels, bool)
        for name in ("bias", "dark"):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.ascontiguousarray(arr, np.float32)
                nf = ~np.isfinite(arr)
                if nf.any():
                    arr = arr.copy()
                    arr[nf] = 0.0
                    bad |= nf
                setattr(self, name, arr)
        self._inv_flat = None
        if self.flat is not None:
            flat = np.asarray(self.flat, np.float32)
            ok = np.isfinite(flat) & (flat > 0)
            inv = np.ones(flat.shape, np.float32)
            np.divide(np.float32(1.0), flat, out=inv, where=ok)
            self._inv_flat = inv
            self._flat_bad = int(np.count_nonzero(~ok))
            bad |= ~ok
        self._bad = bad
        self._prepared = True

    # ---- properties

    @property
    def shape(self) -> tuple[int, int] | None:
        for arr in (self.dark, self.flat, self.bias, self.bad_pixels):
            if arr is not None:
                return tuple(arr.shape)
        return None

    @property
    def bad_mask(self) -> np.ndarray | None:
        """The bad pixels of the calibration itself (mask file | flat ≤ 0 or non-finite | non-finite dark/bias)."""
        if not self._prepared:
            self._prepare()
        return self._bad

    @property
    def bad_pixel_count(self) -> int:
        m = self.bad_mask
        return 0 if m is None else int(np.count_nonzero(m))

    @property
    def is_empty(self) -> bool:
        return self.shape is None

    # ---- applying

    def _note_once(self, key, text) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.notes.append(text)
            if not getattr(self, "_quiet", False):
                log.warning("%s", text)

    def offset(self, exptime_s: float | None, path=None) -> np.ndarray | None:
        """bias + dark · scale for a frame of ``exptime_s`` (cached per exposure time)."""
        if not self._prepared:
            self._prepare()
        if self.dark is None:
            return self.bias
        if exptime_s is None or not math.isfinite(float(exptime_s)) or exptime_s < 0:
            raise FrameError(f"exposure time {exptime_s!r}: a positive EXPTIME is needed to apply the master dark", path)
        t = float(exptime_s)
        if t in self._offset_cache:
            return self._offset_cache[t]
        t_dark = self.dark_exptime_s
        same = abs(t - t_dark) <= _EXPTIME_RTOL * t_dark
        scale = 1.0 if same else t / t_dark
        if self.dark_includes_bias:
            if same:
                off = self.dark
            else:
                self._note_once(("scaled", t), f"EXPTIME = {t:g} s differs from the master dark's {t_dark:g} s and there is "
                                "no master bias: the dark (bias included) is scaled by "
                                f"{scale:.4g}, which scales the bias too; give --biases for an exact correction")
                off = self.dark * np.float32(scale)
        else:
            off = self.dark * np.float32(scale) if not same else self.dark.copy()
            if self.bias is not None:
                off += self.bias
        if len(self._offset_cache) >= 4:
            self._offset_cache.pop(next(iter(self._offset_cache)))
        self._offset_cache[t] = off
        return off

    def apply(self, data, exptime_s: float | None, path=None, *, out: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
        """Calibrate a frame: ``((data − bias − dark · t/t_dark) / flat, bad)``.

        Returns a new float32 array and a bool mask of bad pixels (the calibration's bad pixels,
        pixels with flat ≤ 0 or non-finite, and non-finite results).  Pixels with a bad flat are
        not divided.  ``exptime_s`` is needed when a master dark is loaded.  A frame of another
        size than the calibration is a one-line :class:`FrameError` naming ``path``.  ``out`` (a
        C-contiguous float32 array of the frame's shape) is written into and returned instead of
        a new array: reusing one buffer for a session saves the page faults of a fresh 64 MB
        array (about a third of the time for a 4096² frame).
        """
        if not self._prepared:
            self._prepare()
        data = np.asarray(data)
        if data.ndim != 2:
            raise FrameError(f"frame must be 2-D, has shape {data.shape}", path)
        shape = self.shape
        if shape is not None and data.shape != shape:
            which = next(iter(self.paths.values()), None)
            src = f"the calibration ({Path(which).name})" if which is not None else "the calibration"
            raise FrameError(f"frame is {_shape_text(data.shape)} but {src} is {_shape_text(shape)}", path)
        off = self.offset(exptime_s, path)
        if out is None:
            out = np.empty(data.shape, np.float32)
        elif out.shape != data.shape or out.dtype != np.float32:
            raise DzcError(f"out must be a float32 array of shape {data.shape}, is {out.dtype} {out.shape}")
        if off is not None:
            np.subtract(data, off, out=out)
        else:
            out[...] = data
        if self._inv_flat is not None:
            out *= self._inv_flat
        if data.dtype.kind in "iub":
            mask = self._bad.copy() if self._bad is not None else np.zeros(data.shape, bool)
        else:
            mask = np.isfinite(out)
            np.logical_not(mask, out=mask)
            if self._bad is not None:
                mask |= self._bad
        return out, mask

    # ---- description

    def to_dict(self) -> dict:
        """For the result JSON: the files, the shape, the dark model, the bad-pixel count."""
        d = {
            "files": {k: str(v) for k, v in self.paths.items()},
            "shape": list(self.shape) if self.shape is not None else None,
            "dark_exptime_s": self.dark_exptime_s,
            "dark_includes_bias": self.dark_includes_bias if self.dark is not None else None,
            "bad_pixel_count": self.bad_pixel_count,
            "bad_pixel_file_count": int(np.count_nonzero(self.bad_pixels)) if self.bad_pixels is not None else None,
            "bad_flat_count": getattr(self, "_flat_bad", None),
        }
        if self.notes:
            d["notes"] = list(self.notes)
        return d

    describe = to_dict


def load_dir(calib_dir) -> Calibration:
    """The :class:`Calibration` of a folder written by ``dzc calib build``: master_bias.fits,
    master_dark.fits, master_flat.fits and bad_pixels.fits, whichever are there (when calib.json
    is present, exactly the files it lists)."""
    folder = Path(calib_dir)
    if not folder.is_dir():
        raise DzcError("calibration folder not found" if not folder.exists() else "not a folder", folder)
    names = dict(MASTER_FILES)
    summary = folder / FILE_SUMMARY
    if summary.exists():
        try:
            listed = json.loads(summary.read_text(encoding="utf-8")).get("files", {})
        except (OSError, ValueError, AttributeError) as exc:
            raise DzcError(f"not a readable calib.json ({_msg(exc)})", summary) from None
        names = {k: v for k, v in listed.items() if k in MASTER_FILES and v}
    found = {k: folder / v for k, v in names.items() if (folder / v).exists()}
    missing = [folder / v for k, v in names.items() if k not in found]
    if summary.exists() and missing:
        raise FrameError(f"file not found (listed in {FILE_SUMMARY})", missing[0])
    if not found:
        raise DzcError(f"no calibration files ({', '.join(MASTER_FILES.values())}) in this folder", folder)
    return Calibration.load(**found)


# --------------------------------------------------------------------------- building

@dataclass
class BuildResult:
    """Masters computed by :func:`build_calibration`, not yet written."""

    shape: tuple[int, int]
    bias: np.ndarray | None = None
    dark: np.ndarray | None = None
    flat: np.ndarray | None = None
    bad_pixels: np.ndarray | None = None   #: uint8, 1 = bad
    headers: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    inputs: list = field(default_factory=list)   #: every input file (resolved)

    def write(self, out_dir, *, overwrite: bool = False) -> list[Path]:
        """Write the masters and calib.json into ``out_dir`` (created).  Every file appears whole
        or not at all, and all are renamed into place only after all were written.  Stale
        master files of an earlier build that this one does not make are removed."""
        from ._io import atomic_path

        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise DzcError("is a file, not a folder", out)
        out.mkdir(parents=True, exist_ok=True)
        inputs = {p.resolve() for p in self.inputs}
        todo = [(k, getattr(self, k)) for k in ("bias", "dark", "flat", "bad_pixels") if getattr(self, k) is not None]
        targets = [out / MASTER_FILES[k] for k, _ in todo] + [out / FILE_SUMMARY]
        for t in targets:
            if t.resolve() in inputs:
                raise DzcError("is one of the input frames: refusing to overwrite it", t)
        if not overwrite:
            existing = [t for t in targets if t.exists()]
            if existing:
                raise DzcError("exists already (use --overwrite)", existing[0])
        stale = [out / MASTER_FILES[k] for k in MASTER_FILES if k not in dict(todo) and (out / MASTER_FILES[k]).exists()]
        summary = dict(self.summary)
        summary["files"] = {k: MASTER_FILES[k] for k, _ in todo}
        written = []
        with ExitStack() as stack:
            tmp_json = stack.enter_context(atomic_path(out / FILE_SUMMARY))  # renamed last
            for k, arr in todo:
                tmp = stack.enter_context(atomic_path(out / MASTER_FILES[k], replace_fits=True))
                fits.PrimaryHDU(data=arr, header=self.headers.get(k)).writeto(tmp, overwrite=True)
                written.append(out / MASTER_FILES[k])
            tmp_json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
            written.append(out / FILE_SUMMARY)
        for p in stale:
            if overwrite:
                p.unlink(missing_ok=True)
        return written


def _open_all(files, role, opts) -> list[_Frame]:
    frames = []
    try:
        for p in files:
            frames.append(_Frame(p, role, opts.saturation_adu))
    except BaseException:
        for f in frames:
            f.close()
        raise
    return frames


def _common_exptime(frames: Sequence[_Frame], role: str) -> float:
    for f in frames:
        if f.exptime_s is None:
            raise FrameError(f"missing header keyword EXPTIME (the exposure time of a {role} frame is needed "
                             "to scale the dark)", f.path)
    t0 = frames[0].exptime_s
    for f in frames[1:]:
        if abs(f.exptime_s - t0) > _EXPTIME_RTOL * max(t0, 1e-9) + 1e-6:
            raise FrameError(f"EXPTIME = {f.exptime_s:g} s but {frames[0].name} has {t0:g} s: the {role} frames of "
                             "one master must share the exposure time", f.path)
    return float(t0)


def _base_header(kind: str, n: int, opts: BuildOptions) -> fits.Header:
    from . import __version__

    h = fits.Header()
    h["IMAGETYP"] = (kind, "dzc calibration product")
    h["NCOMBINE"] = (n, "number of frames combined")
    h["COMBINE"] = (opts.combine if n >= 3 else f"{opts.combine}, not clipped", "per-pixel combination of kept values")
    h["CLIPSIG"] = (opts.sigma, "[MAD-sigma] clipping about the pixel median")
    h["CLIPITER"] = (opts.maxiters, "maximum clipping iterations")
    if kind != "MASTER FLAT":
        h["BUNIT"] = ("ADU", "unit of the pixel values")
    h["CREATOR"] = (f"dzc {__version__}", "dzc calib build")
    return h


#: the groups of input frames, in the order they are opened and combined, and their names
_GROUP_ROLES = {"bias": "bias", "dark": "dark", "flat_dark": "flat dark", "flat": "flat"}


def _input_files(src, role: str) -> list[Path] | None:
    """The frames of one group: a folder (its FITS files) or a list of files; None: not given."""
    if src is None:
        return None
    if isinstance(src, (str, bytes)) or hasattr(src, "__fspath__"):
        return list_calib_files(src, role)
    files = [Path(p) for p in src]
    if not files:
        raise DzcError(f"no {role} frames given")
    return files


def _open_groups(groups: dict, opts: BuildOptions, opened: dict) -> tuple[int, int]:
    """Open every group's frames into ``opened`` (the caller closes them) and check that all
    have one size; returns that shape."""
    shape, ref = None, None
    for key, files in groups.items():
        if files is None:
            continue
        opened[key] = _open_all(files, _GROUP_ROLES[key], opts)
        if shape is None:
            shape, ref = opened[key][0].shape, opened[key][0].name
        _check_same_shape(opened[key], shape, ref)
    return shape


def _group_summary(c: Combined, data: np.ndarray) -> dict:
    """calib.json's entry for one master."""
    finite = data[np.isfinite(data)]
    return {"frames": len(c.files), "inputs": [p.name for p in c.files],
            "exptime_s": sorted({t for t in c.exptimes_s if t is not None}),
            "median": float(np.median(finite)) if finite.size else None,
            "clipped_fraction": round(c.clipped_fraction, 6),
            "clipped": len(c.files) >= 3}


class _OffsetModel(NamedTuple):
    """What is subtracted from the flats before their normalisation."""

    calibration: Calibration | None     #: its offset(t) is the flats' offset; None: nothing
    how: str                            #: in words (calib.json)
    key: str                            #: for the DARKSUB header keyword


def _flat_offsets(flats: Sequence[_Frame], model: Calibration | None) -> list:
    """Each flat's offset (bias + dark scaled to its EXPTIME), or None without a model."""
    offsets = []
    for f in flats:
        if model is None:
            offsets.append(None)
            continue
        t = f.exptime_s
        if model.dark is not None and t is None:
            raise FrameError("missing header keyword EXPTIME (needed to scale the dark to the flat)", f.path)
        offsets.append(model.offset(t, f.path))
    return offsets


def _flat_level(f: _Frame, offset) -> float:
    """A flat's level: the median of (flat − offset), from a subsample."""
    img = f.rows(0, f.shape[0])
    if offset is not None:
        img -= offset
    sub = _subsample(img)
    sub = sub[np.isfinite(sub)]
    lev = float(np.median(sub)) if sub.size else float("nan")
    if not (lev > 0):
        raise FrameError(f"median level {lev:g} ADU after the dark/bias subtraction: not a flat field", f.path)
    return lev


def _normalise_flat(flat: np.ndarray, path) -> np.ndarray:
    """Divide the combined flat (in place) by the median of its positive pixels; returns the
    mask of those (finite, > 0) pixels."""
    good = np.isfinite(flat) & (flat > 0)
    sub = _subsample(np.where(good, flat, np.nan))
    sub = sub[np.isfinite(sub)]
    norm = float(np.median(sub)) if sub.size else float("nan")
    if not (norm > 0):
        raise FrameError("the combined flat has no positive pixels", path)
    flat /= np.float32(norm)
    return good


def _flat_header(flat_c: Combined, levels: list, how_key: str, opts: BuildOptions) -> fits.Header:
    h = _base_header("MASTER FLAT", len(flat_c.files), opts)
    texp = [t for t in flat_c.exptimes_s if t is not None]
    if texp:
        h["EXPTIME"] = (float(np.median(texp)), "[s] median exposure time of the flats")
    h["FLATLEV"] = (float(np.median(levels)), "[ADU] median level of the flats, offset removed")
    h["FLATNORM"] = ("median", "normalised to median 1, each flat by its own")
    h["DARKSUB"] = (how_key, "offset subtracted from the flats")
    return h


def _bad_pixel_header(n_bad: int, counts: dict, opts: BuildOptions, ceilings: list) -> fits.Header:
    h = fits.Header()
    h["IMAGETYP"] = ("BAD PIXEL MASK", "dzc calibration product: 1 = bad, 0 = good")
    h["NBAD"] = (n_bad, "bad pixels (any kind)")
    for key, kind, comment in (("NHOT", "hot", "hot in the master dark"),
                               ("NCEIL", "ceiling", "at the ADC ceiling"),
                               ("NFLATLO", "flat_low", "flat response below FLATLO"),
                               ("NFLATHI", "flat_high", "flat response above FLATHI"),
                               ("NUNSTAB", "unstable", "large scatter between darks"),
                               ("NNONFIN", "non_finite", "non-finite master value")):
        if counts[kind] is not None:
            h[key] = (counts[kind], comment)
    h["HOTSIG"] = (opts.hot_sigma, "hot: > local median + HOTSIG MAD-sigma")
    h["UNSTSIG"] = (opts.unstable_sigma, "unstable: log scatter > UNSTSIG MAD-sigma")
    h["FLATLO"] = (opts.flat_low, "bad below this fraction of the local flat")
    h["FLATHI"] = (opts.flat_high, "bad above this fraction of the local flat")
    h["LOCALBOX"] = (opts.local_box_px, "[px] box of the local median")
    if ceilings:
        h["SATURATE"] = (ceilings[0], "[ADU] ADC ceiling used")
    return h


class _Builder:
    """One run of :func:`build_calibration`: the opened frames by group, the masters made so
    far (in ``result``), calib.json's ``summary``, the ``notes`` and the bad pixels by kind."""

    def __init__(self, opts: BuildOptions, opened: dict, shape, progress):
        self.opts = opts
        self.opened = opened
        self.progress = progress
        self.result = BuildResult(shape=shape)
        self.result.inputs = [f.path for fr in opened.values() for f in fr]
        self.summary: dict = {"shape": list(shape), "clipping": opts.clipping()}
        self.notes: list[str] = []
        self.kinds: dict[str, np.ndarray] = {}
        self.bias: np.ndarray | None = None

    def stage_progress(self, stage: str):
        progress = self.progress
        return (lambda i, n: progress(stage, i, n)) if progress is not None else None

    def note_unclipped_groups(self) -> None:
        for key, fr in self.opened.items():
            if len(fr) < 3:
                self.notes.append(f"only {len(fr)} {_GROUP_ROLES[key]} frame(s): combined without clipping (cosmic "
                                  "rays are not rejected; 3 or more frames are needed, 10-20 recommended)")

    def build_bias(self) -> None:
        """The master bias."""
        c = combine_frames(self.opened["bias"], self.opts, progress=self.stage_progress("bias"))
        self.bias = self.result.bias = c.data
        h = _base_header("MASTER BIAS", len(c.files), self.opts)
        h["EXPTIME"] = (float(np.median([t for t in c.exptimes_s if t is not None])) if any(
            t is not None for t in c.exptimes_s) else 0.0, "[s] exposure time of the bias frames")
        self.result.headers["bias"] = h
        self.summary["bias"] = _group_summary(c, c.data)

    def build_dark(self) -> None:
        """The master dark (bias-subtracted when there is a master bias) and its bad pixels."""
        frames, bias = self.opened["dark"], self.bias
        t_dark = _common_exptime(frames, "dark")
        if t_dark <= 0:
            raise FrameError("EXPTIME = 0 s: a dark needs a positive exposure time (give zero-second frames "
                             "as --biases)", frames[0].path)
        dark_c = combine_frames(frames, self.opts, want_scatter=True, progress=self.stage_progress("dark"))
        dark_raw = dark_c.data   # with the bias
        dark = dark_raw - bias if bias is not None else dark_raw
        self.result.dark = dark
        h = _base_header("MASTER DARK", len(dark_c.files), self.opts)
        h["EXPTIME"] = (t_dark, "[s] exposure time the dark signal belongs to")
        h["BIASSUB"] = (bias is not None, "T: master bias subtracted; F: bias included")
        self.result.headers["dark"] = h
        s = self.summary["dark"] = _group_summary(dark_c, dark)
        s["exptime_s"] = t_dark
        s["bias_subtracted"] = bias is not None
        self.dark_bad_pixels(dark, dark_c, s)

    def dark_bad_pixels(self, dark: np.ndarray, dark_c: Combined, s: dict) -> None:
        """Hot pixels, pixels at the ADC ceiling, unstable and non-finite pixels of the dark."""
        opts, kinds = self.opts, self.kinds
        # hot pixels: robust outliers above the local median
        resid = dark - local_median(dark, opts.local_box_px)
        sig = _mad_sigma(_subsample(resid))
        hot_thr = max(opts.hot_sigma * sig, 1.0)
        with np.errstate(invalid="ignore"):
            kinds["hot"] = resid > hot_thr
        del resid
        s["noise_mad_adu"] = round(sig, 4)
        s["hot_threshold_adu"] = round(hot_thr, 4)
        if dark_c.ceiling_count is not None:
            kinds["ceiling"] = dark_c.ceiling_count > len(dark_c.files) // 2
        if dark_c.scatter is not None:
            self.unstable_pixels(dark_c.scatter, s)
        else:
            self.notes.append("fewer than 3 dark frames: unstable pixels not searched")
        kinds["non_finite"] = ~np.isfinite(dark)

    def unstable_pixels(self, scatter: np.ndarray, s: dict) -> None:
        """Pixels whose scatter between the darks is far above the local median scatter."""
        opts = self.opts
        ref_s = local_median(scatter, opts.local_box_px)
        # in log space the scatter's null distribution is nearly symmetric, and its width
        # (hence the threshold) follows from the number of dark frames by itself
        with np.errstate(invalid="ignore", divide="ignore"):
            lr = np.log(np.maximum(scatter, 1e-12) / np.maximum(ref_s, 1e-12))
        lsig = _mad_sigma(_subsample(lr))
        with np.errstate(invalid="ignore"):
            self.kinds["unstable"] = (lr > opts.unstable_sigma * lsig) & (scatter > 2.0 * ref_s)
        s["unstable_threshold_factor"] = round(max(math.exp(opts.unstable_sigma * lsig), 2.0), 4)
        del lr
        s["median_scatter_adu"] = round(float(np.nanmedian(_subsample(scatter))), 4)

    def flat_dark_model(self) -> Calibration:
        """The flats' offset from the master flat dark (the dark signal without the bias when
        there is a master bias; a zero-second flat dark is a bias)."""
        bias = self.bias
        t_fd = _common_exptime(self.opened["flat_dark"], "flat dark")
        fd = combine_frames(self.opened["flat_dark"], self.opts, progress=self.stage_progress("flat dark"))
        self.summary["flat_dark"] = _group_summary(fd, fd.data)
        self.summary["flat_dark"]["exptime_s"] = t_fd
        if t_fd <= 0:
            return Calibration(bias=fd.data)
        model = Calibration(dark=fd.data.copy(), dark_exptime_s=t_fd, dark_includes_bias=True)
        if bias is not None:
            model.dark -= bias
            model.dark_includes_bias = False
            model.bias = bias
        return model

    def flat_offset_model(self) -> _OffsetModel:
        """What to subtract from the flats: the flat darks, else the master bias and dark, else
        the bias, else nothing (with a note)."""
        bias, result = self.bias, self.result
        if "flat_dark" in self.opened:
            model = self.flat_dark_model()
            return _OffsetModel(model, "master flat dark" + (" (bias separate)" if bias is not None else ""), "FLATDARK")
        if result.dark is not None:
            model = Calibration(dark=result.dark, dark_exptime_s=float(result.headers["dark"]["EXPTIME"]),
                                dark_includes_bias=bias is None, bias=bias)
            how = "master bias + master dark scaled to EXPTIME" if bias is not None else "master dark (bias included)"
            return _OffsetModel(model, how, "BIAS+DARK" if bias is not None else "DARK")
        if bias is not None:
            return _OffsetModel(Calibration(bias=bias), "master bias (dark current of the flats neglected)", "BIAS")
        self.notes.append("flats not dark- or bias-subtracted (no --flat-darks, --darks or --biases): the "
                          "offset level biases the normalisation")
        return _OffsetModel(None, "none", "NONE")

    def build_flat(self) -> None:
        """The master flat: each flat minus its offset and divided by its level, combined,
        normalised to median 1; and its bad pixels."""
        flats_fr = self.opened["flat"]
        model, how, how_key = self.flat_offset_model()
        if model is not None:
            model._quiet = True   # its notes are reported with the build's notes
        offsets = _flat_offsets(flats_fr, model)
        self.notes += [f"flats: {n}" for n in model.notes] if model is not None else []
        levels = [_flat_level(f, off) for f, off in zip(flats_fr, offsets)]
        flat_c = combine_frames(flats_fr, self.opts, offsets=offsets, levels=levels, progress=self.stage_progress("flat"))
        flat = flat_c.data
        good = _normalise_flat(flat, flats_fr[0].path)
        self.result.flat = flat
        self.result.headers["flat"] = _flat_header(flat_c, levels, how_key, self.opts)
        self.summary["flat"] = _group_summary(flat_c, flat)
        self.summary["flat"].update({"levels_adu": [round(v, 3) for v in levels], "offset_subtracted": how,
                                     "normalisation": "each flat divided by its median, combined, the result "
                                                      "divided by its median"})
        self.flat_bad_pixels(flat, good, flat_c)

    def flat_bad_pixels(self, flat: np.ndarray, good: np.ndarray, flat_c: Combined) -> None:
        """Low and high response against the local flat, pixels at the ADC ceiling, non-finite."""
        opts, kinds = self.opts, self.kinds
        ratio = np.where(good, flat, 0.0) / local_median(np.where(good, flat, np.nan), opts.local_box_px)
        with np.errstate(invalid="ignore"):
            kinds["flat_low"] = ~(ratio >= opts.flat_low)   # includes flat <= 0 and non-finite
            kinds["flat_high"] = ratio > opts.flat_high
        del ratio
        if flat_c.ceiling_count is not None:
            sat = flat_c.ceiling_count > len(flat_c.files) // 2
            kinds["ceiling"] = kinds["ceiling"] | sat if "ceiling" in kinds else sat
        nf = ~np.isfinite(flat)
        kinds["non_finite"] = kinds["non_finite"] | nf if "non_finite" in kinds else nf

    def build_bad_pixels(self) -> None:
        """The bad-pixel mask: pixels bad in any way."""
        opts, kinds = self.opts, self.kinds
        bad = np.zeros(self.result.shape, bool)
        for m in kinds.values():
            bad |= m
        self.result.bad_pixels = bad.astype(np.uint8)
        counts = {k: int(np.count_nonzero(kinds[k])) if k in kinds else None for k in BAD_KINDS}
        ceilings = sorted({f.ceiling_adu for fr in self.opened.values() for f in fr if f.ceiling_adu is not None})
        self.result.headers["bad_pixels"] = _bad_pixel_header(int(np.count_nonzero(bad)), counts, opts, ceilings)
        self.summary["bad_pixels"] = {
            "total": int(np.count_nonzero(bad)), "fraction": round(float(np.count_nonzero(bad)) / bad.size, 8),
            "by_kind": {k: v for k, v in counts.items() if v is not None},
            "thresholds": {"hot_sigma": opts.hot_sigma, "unstable_sigma": opts.unstable_sigma,
                           "flat_low": opts.flat_low, "flat_high": opts.flat_high,
                           "local_box_px": opts.local_box_px, "ceiling_adu": ceilings or None},
        }

    def finish(self) -> BuildResult:
        """The result with calib.json's summary (version, time, the notes, logged)."""
        from datetime import datetime, timezone

        from . import __version__

        self.result.summary = {"dzc_version": __version__,
                               "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                               **self.summary, "notes": self.notes}
        for n in self.notes:
            log.warning("%s", n)
        return self.result


def build_calibration(*, darks=None, flats=None, biases=None, flat_darks=None,
                      options: BuildOptions | None = None,
                      progress: Callable[[str, int, int], None] | None = None) -> BuildResult:
    """Combine calibration frames (folders, or lists of files) into masters and a bad-pixel mask.

    See the module docstring and ``docs/calib.md`` for the method.  All inputs are checked (same
    2-D size, readable) before any pixel is combined; nothing is written here (see
    :meth:`BuildResult.write`)."""
    opts = options or BuildOptions()
    opts.check()
    if darks is None and flats is None and biases is None:
        raise DzcError("nothing to build: give --darks and/or --flats (and --biases)")
    groups = {"bias": _input_files(biases, "bias"), "dark": _input_files(darks, "dark"),
              "flat_dark": _input_files(flat_darks, "flat dark"), "flat": _input_files(flats, "flat")}
    opened: dict[str, list[_Frame]] = {}
    try:
        builder = _Builder(opts, opened, _open_groups(groups, opts, opened), progress)
        builder.note_unclipped_groups()
        if "bias" in opened:
            builder.build_bias()
        if "dark" in opened:
            builder.build_dark()
        if "flat" in opened:
            builder.build_flat()
        if builder.kinds:
            builder.build_bad_pixels()
        return builder.finish()
    finally:
        for fr in opened.values():
            for f in fr:
                f.close()
