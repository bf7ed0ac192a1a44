"""Blind star identification: a frame without (or with a wrong) approximate position.

When a frame's header position is missing or wrong, :func:`blind_identify` finds where on the
sky the frame looks, using only the star list, the approximate plate scale (±2 %) and a
whole-sky *pattern index* of the catalogue.  It then hands over to the local identification
(:func:`dzc.identify.identify`) with the found position as the prior and accepts only that
verdict (see docs/identify.md, "Blind identification").

The index (:class:`BlindIndex`), one per field-size bucket, is built once from the catalogue
(deterministic, about 10–40 s) and cached in ``$DZC_CACHE_DIR`` (default ``~/.cache/dzc``):

1. *Pattern stars.*  The catalogue by magnitude; a star with a brighter one within 1 % of the
   bucket radius R is left out (it would be blended in the image).
2. *Fields.*  Circles of radius R centred on a Fibonacci lattice (spacing ``lattice_step``·R)
   cover the sky; in each, the ``stars_per_field`` (K) brightest pattern stars are taken.
3. *Patterns.*  Every 4-star subset of every field's K stars (deduplicated).  The code of a
   pattern is its 6 pairwise separations, sorted, divided by the largest: 5 ratios invariant
   under rotation, mirroring and scale.  The ratios, quantised in bins of ``bin_width``, are
   hashed into a table of buckets.

A frame is solved by the same steps in reverse: the image stars inside the circle of radius R
about the frame centre (directions from the nominal scale), the brightest ``max_image_stars``
of them; every 4-subset, brightest first; its code looked up within a tolerance (from
``ratio_tolerance`` and the centroid error), the largest separation must agree with the
catalogue pattern's to ±``scale_tolerance``.  Each hit gives a similarity (rotation, parity,
scale, centre); a quick count of coincidences of the brighter stars filters it, and
:func:`dzc.identify.identify` with the hit's centre as the prior verifies it.  The false-match
probability of the result is identify's multiplied by the number of pattern hypotheses tried.

Pixel convention: origin 0 at the centre of the first pixel, x = column, y = row
(docs/architecture.md).  Directions are ICRS.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numba
import numpy as np
from scipy.spatial import cKDTree

from ._io import atomic_open
from .catalog import Catalog, cache_dir as default_cache_dir, cache_lock, position_at_epoch
from .errors import CatalogError, SolveError
from .geometry import ARCSEC_PER_RAD, angle_between_rad, dir_to_radec, gnomonic, gnomonic_inverse, radec_to_dir
from ._identify_kernels import doubled_rows   # the JIT dispatcher: blind's own kernels call it
from .identify import (Identification, MatchFigures, RoughTransform, check_image_stars, check_scale_and_center,
                       identify, log10_binom_sf, similarity_from_points)

log = logging.getLogger(__name__)

__all__ = ["BlindIndex", "BlindResult", "blind_identify", "index_radius_for_field_deg", "RADIUS_BUCKETS_DEG",
           "INDEX_VERSION"]

#: version of the index file layout and of the build algorithm (part of the cache file name)
INDEX_VERSION = 1

#: the field-size buckets: radius R (deg) of the index's pattern fields, 2^(k/4)°, 0.5°–8°
RADIUS_BUCKETS_DEG = tuple(round(2.0 ** (k / 4.0), 4) for k in range(-4, 13))

#: defaults of the index
STARS_PER_FIELD = 8
LATTICE_STEP = 0.25
SEPARATION_FRAC = 0.01
BIN_WIDTH = 0.01

_PAIRS = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)], dtype=np.int64)
_PERMS = np.array(list(itertools.permutations(range(4))), dtype=np.int64)
_PAIR_INDEX = np.full((4, 4), -1, dtype=np.int64)
for _k, (_a, _b) in enumerate(_PAIRS):
    _PAIR_INDEX[_a, _b] = _PAIR_INDEX[_b, _a] = _k
_HASH_MULT = np.uint64(0x9E3779B97F4A7C15)
_KEY_BITS = 7  # bits per quantised ratio (bin_width ≥ 1/127)


def index_radius_for_field_deg(short_side_deg: float) -> float:
    """The bucket radius (deg) for a frame whose shorter side spans ``short_side_deg``: the
    largest of :data:`RADIUS_BUCKETS_DEG` whose circle fits in the frame (with 3 % margin for
    the scale error)."""
    half = 0.5 * float(short_side_deg) / 1.03
    fits = [r for r in RADIUS_BUCKETS_DEG if r <= half]
    if not fits:
        raise SolveError(f"blind identification: a {short_side_deg:.3g}° field is smaller than the smallest "
                         f"index bucket ({2 * RADIUS_BUCKETS_DEG[0] * 1.03:.2g}°)")
    return fits[-1]


def _chord(angle_rad):
    return 2.0 * np.sin(np.asarray(angle_rad) / 2.0)


# --------------------------------------------------------------------------- catalogue identity

_DIGESTS: dict = {}


def _catalog_digest(cat: Catalog) -> str:
    """Content hash of a catalogue store's stars (cached per file, size and mtime)."""
    try:
        st = cat.path.stat()
        key = (str(cat.path), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _DIGESTS:
        return _DIGESTS[key]
    h = hashlib.blake2b(digest_size=10)
    h.update(np.ascontiguousarray(np.asarray(cat.stars)).view(np.uint8).tobytes())
    d = h.hexdigest()
    if key is not None:
        _DIGESTS[key] = d
    return d


def _open_catalog(catalog) -> Catalog:
    if isinstance(catalog, Catalog):
        return catalog
    return Catalog.open(catalog)


# --------------------------------------------------------------------------- building

def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _top_k_in_fields(v: np.ndarray, centres: np.ndarray, radius_rad: float, k: int) -> np.ndarray:
    """Rows (n_fields, k) of the first k (= brightest, ``v`` sorted by magnitude) points within
    ``radius_rad`` of each centre, −1 padded.  Brighter prefixes are tried first: when a prefix
    holds ≥ k points of a field, they are the field's k brightest."""
    out = np.full((len(centres), k), -1, dtype=np.int64)
    todo = np.arange(len(centres))
    r = float(_chord(radius_rad))
    disc_frac = max((1.0 - math.cos(radius_rad)) / 2.0, 1e-12)
    m = int(min(len(v), max(4 * k / disc_frac, 1000)))
    while len(todo):
        tree = cKDTree(v[:m])
        lists = tree.query_ball_point(centres[todo], r, return_sorted=True, workers=-1)
        lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        done = (lens >= k) | (m >= len(v))
        for row, lst in zip(todo[done], lists[done]):
            lst = lst[:k]
            out[row, : len(lst)] = lst
        todo = todo[~done]
        m = min(len(v), m * 4)
    return out


def _pattern_codes(dirs4: np.ndarray):
    """Sorted separations (chords, (P, 6)) of 4-star patterns ``dirs4`` (P, 4, 3)."""
    e = np.linalg.norm(dirs4[:, _PAIRS[:, 0]] - dirs4[:, _PAIRS[:, 1]], axis=2)
    e.sort(axis=1)
    return e


def _hash_bucket(key: np.ndarray, bits: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        return ((key.astype(np.uint64) * _HASH_MULT) >> np.uint64(64 - bits)).astype(np.int64)


def _quantised_key(ratios: np.ndarray, bin_width: float) -> np.ndarray:
    b = np.floor(ratios / bin_width).astype(np.int64)
    b = np.clip(b, 0, (1 << _KEY_BITS) - 1)
    key = np.zeros(len(b), dtype=np.int64)
    for i in range(b.shape[1]):
        key |= b[:, i] << (_KEY_BITS * i)
    return key


def _check_build(R: float, radius_deg, stars_per_field, bin_width) -> None:
    """A one-line :class:`SolveError` for index parameters out of range."""
    if not (0 < R < math.radians(30)):
        raise SolveError(f"blind index: radius_deg must be in (0°, 30°), got {radius_deg}")
    if not (4 <= int(stars_per_field) <= 16):
        raise SolveError(f"blind index: stars_per_field must be 4..16, got {stars_per_field}")
    if not (1.0 / ((1 << _KEY_BITS) - 1) <= bin_width <= 0.1):
        raise SolveError(f"blind index: bin_width must be in [1/127, 0.1], got {bin_width}")


def _region_centre(region) -> np.ndarray:
    return radec_to_dir(float(region[0]), float(region[1]))


def _pattern_stars(stars: np.ndarray, R: float, region, separation_frac: float):
    """Step 1: the catalogue's directions and rows by magnitude (then catalog_id), within the
    region's cap widened by the field radius R, without the stars that have a brighter one
    within ``separation_frac`` · R."""
    mag = np.asarray(stars["mag"], dtype=float)
    mag = np.where(np.isfinite(mag), mag, np.inf)
    order = np.lexsort((np.asarray(stars["catalog_id"]), mag))
    v = radec_to_dir(np.asarray(stars["ra_deg"])[order], np.asarray(stars["dec_deg"])[order])
    rows = order
    if region is not None:
        keep = v @ _region_centre(region) >= math.cos(min(math.radians(float(region[2])) + 1.05 * R, math.pi))
        v, rows = v[keep], rows[keep]
    # pattern stars: no brighter star within separation_frac · R
    if len(v) >= 2:
        pairs = cKDTree(v).query_pairs(float(_chord(separation_frac * R)), output_type="ndarray")
        drop = np.zeros(len(v), bool)
        drop[np.maximum(pairs[:, 0], pairs[:, 1])] = True
        v, rows = v[~drop], rows[~drop]
    return v, rows


def _field_star_sets(v: np.ndarray, R: float, K: int, lattice_step: float, region) -> np.ndarray:
    """Step 2: the distinct sets (rows ascending, −1 padded) of the K brightest pattern stars
    of the fields of radius R centred on a Fibonacci lattice of spacing ``lattice_step`` · R;
    fields with fewer than 4 stars are left out."""
    n_fields = int(math.ceil(4.0 * math.pi / (lattice_step * R) ** 2))
    centres = _fibonacci_sphere(n_fields)
    if region is not None:
        centres = centres[centres @ _region_centre(region) >= math.cos(min(math.radians(float(region[2])), math.pi))]
    top = _top_k_in_fields(v, centres, R, K) if len(v) and len(centres) else np.zeros((0, K), np.int64)
    top = top[np.count_nonzero(top >= 0, axis=1) >= 4]
    return np.unique(top, axis=0) if len(top) else top


def _four_star_patterns(sets: np.ndarray, K: int) -> np.ndarray:
    """Step 3: every 4-subset of every set's stars (the rows are sorted ascending, −1 last),
    each pattern once (P, 4)."""
    counts = np.count_nonzero(sets >= 0, axis=1)
    comb = np.array(list(itertools.combinations(range(K), 4)), dtype=np.int64)
    pat_chunks = []
    for n in range(4, K + 1):
        s_n = sets[counts == n]
        if not len(s_n):
            continue
        c_n = comb[comb[:, 3] < n]
        pat_chunks.append(s_n[:, c_n].reshape(-1, 4))
    pats = np.concatenate(pat_chunks) if pat_chunks else np.zeros((0, 4), np.int64)
    if len(pats):
        hi = (pats[:, 0] << 32) | pats[:, 1]
        lo = (pats[:, 2] << 32) | pats[:, 3]
        o = np.lexsort((lo, hi))
        hi, lo = hi[o], lo[o]
        first = np.ones(len(o), bool)
        first[1:] = (hi[1:] != hi[:-1]) | (lo[1:] != lo[:-1])
        pats = pats[o[first]]
    return pats


def _hash_table(v: np.ndarray, pats: np.ndarray, bin_width: float):
    """The patterns' codes hashed into about P/2 buckets: the patterns sorted by bucket, the
    bucket starts (2^bits + 1) and bits."""
    P = len(pats)
    bits = max(4, int(math.ceil(math.log2(max(P, 1) / 2.0))))  # about 2 patterns per bucket
    buckets = np.empty(P, dtype=np.int64)
    for a in range(0, P, 2_000_000):
        e = _pattern_codes(v[pats[a:a + 2_000_000]])
        ratios = e[:, :5] / e[:, 5:6]
        buckets[a:a + 2_000_000] = _hash_bucket(_quantised_key(ratios, bin_width), bits)
    o = np.argsort(buckets, kind="stable")
    starts = np.searchsorted(buckets[o], np.arange((1 << bits) + 1)).astype(np.int32)
    return pats[o], starts, bits


# --------------------------------------------------------------------------- the index

@dataclass
class BlindIndex:
    """A whole-sky (or regional) pattern index of a catalogue for one field-size bucket.

    Build with :meth:`build`, or get the cached one with :meth:`open`.  Attributes:
    ``radius_deg`` (R of the pattern fields), ``stars_per_field``, ``lattice_step`` (in units of
    R), ``separation_frac``, ``bin_width``, ``catalog_digest`` and ``catalog_name`` (the
    catalogue it was built from), ``region`` (``(ra_deg, dec_deg, radius_deg)`` or None for the
    whole sky), ``star_dirs_icrs`` (S, 3: the pattern stars at the catalogue epoch),
    ``star_rows`` (S: their rows in ``Catalog.stars``), ``star_mag``, ``patterns`` (P, 4: star
    indices, sorted by hash bucket), ``bucket_starts`` (2^hash_bits + 1), ``build_s`` and
    ``path`` (the cache file, if any).
    """

    radius_deg: float
    stars_per_field: int
    lattice_step: float
    separation_frac: float
    bin_width: float
    catalog_digest: str
    catalog_name: str
    region: tuple | None
    star_dirs_icrs: np.ndarray
    star_rows: np.ndarray
    star_mag: np.ndarray
    patterns: np.ndarray
    bucket_starts: np.ndarray
    hash_bits: int
    build_s: float = float("nan")
    path: Path | None = None

    # -- properties ------------------------------------------------------------------------
    @property
    def n_patterns(self) -> int:
        return int(len(self.patterns))

    @property
    def n_stars(self) -> int:
        return int(len(self.star_rows))

    @property
    def nbytes(self) -> int:
        """Size of the arrays in memory (bytes)."""
        return int(sum(a.nbytes for a in (self.star_dirs_icrs, self.star_rows, self.star_mag, self.patterns,
                                          self.bucket_starts)))

    def params(self) -> dict:
        return dict(version=INDEX_VERSION, radius_deg=self.radius_deg, stars_per_field=self.stars_per_field,
                    lattice_step=self.lattice_step, separation_frac=self.separation_frac,
                    bin_width=self.bin_width, catalog_digest=self.catalog_digest, catalog_name=self.catalog_name,
                    region=None if self.region is None else list(self.region), hash_bits=self.hash_bits,
                    build_s=self.build_s, n_patterns=self.n_patterns, n_stars=self.n_stars)

    def __repr__(self) -> str:
        return (f"<BlindIndex R={self.radius_deg}° K={self.stars_per_field}: {self.n_stars} stars, "
                f"{self.n_patterns} patterns, catalogue {self.catalog_digest}>")

    # -- building ----------------------------------------------------------------------------
    @classmethod
    def build(cls, catalog=None, *, radius_deg: float, stars_per_field: int = STARS_PER_FIELD,
              lattice_step: float = LATTICE_STEP, separation_frac: float = SEPARATION_FRAC,
              bin_width: float = BIN_WIDTH, region=None) -> "BlindIndex":
        """Build the index of ``catalog`` (a :class:`~dzc.catalog.Catalog`, a store path, or None
        for the embedded default store) for pattern fields of radius ``radius_deg``.

        ``region`` = ``(ra_deg, dec_deg, radius_deg)`` restricts the index to fields centred in
        that cap (for tests and special uses); None covers the whole sky.  Deterministic.
        """
        t0 = time.perf_counter()
        cat = _open_catalog(catalog)
        R = math.radians(float(radius_deg))
        _check_build(R, radius_deg, stars_per_field, bin_width)
        K = int(stars_per_field)
        v, rows = _pattern_stars(cat.stars, R, region, separation_frac)
        sets = _field_star_sets(v, R, K, lattice_step, region)
        pats = _four_star_patterns(sets, K)
        used, inv = np.unique(pats, return_inverse=True)
        pats = inv.reshape(-1, 4)
        v_used, rows_used = v[used], rows[used]
        pats, starts, bits = _hash_table(v_used, pats, bin_width)
        pat_dtype = np.uint16 if len(used) < 65536 else np.int32
        mag_used = np.asarray(cat.stars["mag"], dtype=np.float32)[rows_used]
        build_s = time.perf_counter() - t0
        return cls(radius_deg=float(radius_deg), stars_per_field=K, lattice_step=float(lattice_step),
                   separation_frac=float(separation_frac), bin_width=float(bin_width),
                   catalog_digest=_catalog_digest(cat), catalog_name=str(cat.name),
                   region=None if region is None else tuple(float(x) for x in region),
                   star_dirs_icrs=np.ascontiguousarray(v_used), star_rows=rows_used.astype(np.int64),
                   star_mag=mag_used, patterns=np.ascontiguousarray(pats.astype(pat_dtype)),
                   bucket_starts=starts, hash_bits=bits, build_s=build_s)

    # -- files -------------------------------------------------------------------------------
    def save(self, path) -> Path:
        """Write the index (uncompressed .npz, CRC-checked on reading) atomically."""
        path = Path(path)
        with atomic_open(path, "wb", mkdir=True) as f:
            np.savez(f, header=np.frombuffer(json.dumps(self.params(), sort_keys=True).encode(), np.uint8),
                     star_dirs_icrs=self.star_dirs_icrs, star_rows=self.star_rows, star_mag=self.star_mag,
                     patterns=self.patterns, bucket_starts=self.bucket_starts)
        self.path = path
        return path

    @classmethod
    def load(cls, path) -> "BlindIndex":
        """Read an index file; raises :class:`~dzc.errors.CatalogError` if it is unreadable,
        corrupt or of another version."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                hdr = json.loads(bytes(z["header"]).decode())
                arrays = {k: z[k] for k in ("star_dirs_icrs", "star_rows", "star_mag", "patterns",
                                            "bucket_starts")}
        except FileNotFoundError:
            raise CatalogError("blind index not found", path=path) from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
            raise CatalogError(f"corrupt blind index ({type(exc).__name__}: {exc})", path=path) from None
        if hdr.get("version") != INDEX_VERSION:
            raise CatalogError(f"blind index version {hdr.get('version')} is not {INDEX_VERSION}", path=path)
        bits = int(hdr["hash_bits"])
        p, s = arrays["patterns"], arrays["star_dirs_icrs"]
        ok = (arrays["bucket_starts"].shape == ((1 << bits) + 1,) and p.ndim == 2 and p.shape[1] == 4
              and s.ndim == 2 and s.shape[1] == 3 and len(arrays["star_rows"]) == len(s) == len(arrays["star_mag"])
              and len(p) == int(hdr["n_patterns"]) and int(arrays["bucket_starts"][-1]) == len(p)
              and (len(p) == 0 or int(p.max()) < len(s)))
        if not ok:
            raise CatalogError("corrupt blind index (inconsistent arrays)", path=path)
        return cls(radius_deg=float(hdr["radius_deg"]), stars_per_field=int(hdr["stars_per_field"]),
                   lattice_step=float(hdr["lattice_step"]), separation_frac=float(hdr["separation_frac"]),
                   bin_width=float(hdr["bin_width"]), catalog_digest=hdr["catalog_digest"],
                   catalog_name=hdr["catalog_name"], region=None if hdr["region"] is None else tuple(hdr["region"]),
                   hash_bits=bits, build_s=float(hdr.get("build_s", float("nan"))), path=path, **arrays)

    @staticmethod
    def cache_path(catalog=None, *, radius_deg: float, stars_per_field: int = STARS_PER_FIELD,
                   lattice_step: float = LATTICE_STEP, separation_frac: float = SEPARATION_FRAC,
                   bin_width: float = BIN_WIDTH, region=None, cache_dir=None) -> Path:
        """The cache file of an index: ``<cache dir>/dzc-blind-<catalogue digest>-r<R in mdeg>
        -k<K>-s<step>-p<sep>-q<bin>[-reg<ra>_<dec>_<r>]-v<version>.npz``."""
        cat = _open_catalog(catalog)
        name = (f"dzc-blind-{_catalog_digest(cat)}-r{int(round(radius_deg * 1000))}-k{int(stars_per_field)}"
                f"-s{lattice_step:g}-p{separation_frac:g}-q{bin_width:g}")
        if region is not None:
            name += "-reg" + "_".join(f"{float(x):g}" for x in region)
        name += f"-v{INDEX_VERSION}.npz"
        return (Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()) / name

    @classmethod
    def open(cls, catalog=None, *, radius_deg: float | None = None, fov_deg: float | None = None,
             cache_dir=None, rebuild: bool = False, **build_kw) -> "BlindIndex":
        """The cached index of ``catalog`` for the bucket ``radius_deg`` (or the bucket of a frame
        whose shorter side is ``fov_deg``), built and written on first use.

        The file lives in ``cache_dir`` (default ``$DZC_CACHE_DIR``, else ``~/.cache/dzc``; see
        :meth:`cache_path`).  A corrupt or unreadable file is rebuilt.  Concurrent builders are
        serialised with a lock file; the file is written to a temporary file and renamed.
        Indexes already loaded in this process are reused.
        """
        if radius_deg is None:
            if fov_deg is None:
                raise SolveError("BlindIndex.open: give radius_deg or fov_deg")
            radius_deg = index_radius_for_field_deg(fov_deg)
        cat = _open_catalog(catalog)
        path = cls.cache_path(cat, radius_deg=radius_deg, cache_dir=cache_dir, **build_kw)
        if not rebuild:
            idx = _loaded_index(path)
            if idx is not None:
                return idx
        path.parent.mkdir(parents=True, exist_ok=True)
        with cache_lock(path):
            if not rebuild:
                idx = _loaded_index(path)
                if idx is not None:
                    return idx
            log.info("building the blind-identification index %s (once)", path)
            idx = cls.build(cat, radius_deg=radius_deg, **build_kw)
            idx.save(path)
        st = path.stat()
        _LOADED[str(path)] = ((st.st_size, st.st_mtime_ns), idx)
        return idx


_LOADED: dict = {}


def _loaded_index(path: Path) -> BlindIndex | None:
    """The index at ``path`` from the in-process cache or the file; None if absent or corrupt."""
    try:
        st = path.stat()
    except OSError:
        return None
    key = (st.st_size, st.st_mtime_ns)
    hit = _LOADED.get(str(path))
    if hit is not None and hit[0] == key:
        return hit[1]
    try:
        idx = BlindIndex.load(path)
    except CatalogError as exc:
        log.warning("%s; rebuilding it", exc)
        return None
    _LOADED[str(path)] = (key, idx)
    return idx


# --------------------------------------------------------------------------- lookup kernel
# The kernel's steps are inlined into it (numba ``inline="always"``): as separate functions their
# array arguments could alias, which costs the hot loop over the table's patterns a few per cent.

@numba.njit(cache=True, nogil=True, inline="always")
def _sorted_separations(dirs, quads, row, pairs, raw, e):  # pragma: no cover - compiled
    """The 6 separations (chords) of the 4 stars ``quads[row]`` of ``dirs``: in ``raw`` in the
    order of ``pairs``, in ``e`` sorted (insertion sort)."""
    for p in range(6):
        a = quads[row, pairs[p, 0]]
        b = quads[row, pairs[p, 1]]
        d = 0.0
        for q in range(3):
            t = dirs[a, q] - dirs[b, q]
            d += t * t
        raw[p] = math.sqrt(d)
        e[p] = raw[p]
    for i in range(1, 6):
        v = e[i]
        j = i - 1
        while j >= 0 and e[j] > v:
            e[j + 1] = e[j]
            j -= 1
        e[j + 1] = v


@numba.njit(cache=True, nogil=True, inline="always")
def _code_bins(e, eps, bin_width, kmax, r, lo, nb, cnt):  # pragma: no cover - compiled
    """The 5 ratios ``r`` of the sorted separations ``e`` to the largest, and per ratio the
    first bin ``lo`` and the number ``nb`` of bins within ±``eps`` (``cnt`` zeroed); returns
    the number of bin combinations."""
    ntot = 1
    for q in range(5):
        r[q] = e[q] / e[5]
        l = int(math.floor((r[q] - eps) / bin_width))
        h = int(math.floor((r[q] + eps) / bin_width))
        if l < 0:
            l = 0
        if h > kmax:
            h = kmax
        lo[q] = l
        nb[q] = h - l + 1
        cnt[q] = 0
        ntot *= nb[q]
    return ntot


@numba.njit(cache=True, nogil=True, inline="always")
def _next_key(lo, nb, cnt, key_bits):  # pragma: no cover - compiled
    """The quantised key of the bin combination ``lo + cnt``; advances ``cnt`` to the next
    combination (mixed radix ``nb``)."""
    key = 0
    for q in range(5):
        key |= (lo[q] + cnt[q]) << (key_bits * q)
    for q in range(5):
        cnt[q] += 1
        if cnt[q] < nb[q]:
            break
        cnt[q] = 0
    return key


@numba.njit(cache=True, nogil=True, inline="always")
def _worst_ratio_difference(e_c, r_i):  # pragma: no cover - compiled
    """The largest difference between the ratios of the sorted separations ``e_c`` and ``r_i``."""
    worst = 0.0
    for q in range(5):
        dr = abs(e_c[q] / e_c[5] - r_i[q])
        if dr > worst:
            worst = dr
    return worst


@numba.njit(cache=True, nogil=True, inline="always")
def _found_before(out, first, m, pattern):  # pragma: no cover - compiled
    """Whether ``pattern`` is among the hits ``out[first:m]`` (those of the current combo)."""
    for k in range(first, m):
        if out[k, 1] == pattern:
            return True
    return False


@numba.njit(cache=True, nogil=True, inline="always")
def _best_permutation(raw_i, raw_c, s, pairs, perms, pair_index):  # pragma: no cover - compiled
    """The vertex correspondence: the permutation (row of ``perms``) of the pattern's vertices
    that best maps the image separations ``raw_i`` × ``s`` on the catalogue's ``raw_c``."""
    best = 1e300
    bp = 0
    for pp in range(24):
        cost = 0.0
        for p in range(6):
            kk = pair_index[perms[pp, pairs[p, 0]], perms[pp, pairs[p, 1]]]
            t = raw_i[p] * s - raw_c[kk]
            cost += t * t
        if cost < best:
            best = cost
            bp = pp
    return bp


@numba.njit(cache=True, nogil=True)
def _lookup_kernel(img_v, combos, star_v, patterns, starts, bits, bin_width, key_bits, eps0, eps_abs,
                   max_eps, scale_tol, min_edge, pairs, perms, pair_index):  # pragma: no cover - compiled
    """Look the image 4-star ``combos`` up in the pattern table.

    Returns rows (combo, pattern, p0, p1, p2, p3) — p_i the pattern's vertex (0..3) matching the
    combo's vertex i — and per row the scale ratio (catalogue / image largest separation) and
    the largest ratio difference.
    """
    out = np.empty((256, 6), dtype=np.int64)
    outf = np.empty((256, 2), dtype=np.float64)
    m = 0
    e_i, raw_i, e_c, raw_c, r_i = np.empty(6), np.empty(6), np.empty(6), np.empty(6), np.empty(5)
    lo, nb, cnt = np.empty(5, dtype=np.int64), np.empty(5, dtype=np.int64), np.empty(5, dtype=np.int64)
    mult = np.uint64(0x9E3779B97F4A7C15)
    shift = np.uint64(64 - bits)
    kmax = (1 << key_bits) - 1
    for c in range(combos.shape[0]):
        _sorted_separations(img_v, combos, c, pairs, raw_i, e_i)
        e6 = e_i[5]
        if e6 < min_edge or e_i[0] <= 0.0:
            continue
        eps = eps0 + eps_abs / e6
        if eps > max_eps:
            eps = max_eps
        ntot = _code_bins(e_i, eps, bin_width, kmax, r_i, lo, nb, cnt)
        first_out = m
        for _t in range(ntot):
            key = _next_key(lo, nb, cnt, key_bits)
            bkt = np.int64((np.uint64(key) * mult) >> shift)
            for pi in range(starts[bkt], starts[bkt + 1]):
                _sorted_separations(star_v, patterns, pi, pairs, raw_c, e_c)
                s = e_c[5] / e6
                if abs(s - 1.0) > scale_tol:
                    continue
                worst = _worst_ratio_difference(e_c, r_i)
                if worst > eps or _found_before(out, first_out, m, pi):
                    continue
                bp = _best_permutation(raw_i, raw_c, s, pairs, perms, pair_index)
                if m == len(out):
                    out, outf = doubled_rows(out), doubled_rows(outf)
                out[m, 0] = c
                out[m, 1] = pi
                out[m, 2:] = perms[bp]
                outf[m, 0] = s
                outf[m, 1] = worst
                m += 1
    return out[:m], outf[:m]


def _combos_brightest_first(n: int) -> np.ndarray:
    """All 4-subsets of range(n), ordered by their faintest member, then lexicographically."""
    out = [(*c, last) for last in range(3, n) for c in itertools.combinations(range(last), 3)]
    return np.array(out, dtype=np.int64).reshape(-1, 4)


# --------------------------------------------------------------------------- result

@dataclass
class BlindResult(MatchFigures):
    """Result of :func:`blind_identify`.

    ``ok`` is True only when a match was found and verified; ``reason`` says why not (one line).
    On success:

    * ``ra_deg``, ``dec_deg``: ICRS direction of the frame centre ((nx − 1)/2, (ny − 1)/2),
      origin 0 (at ``epoch_jyear``'s catalogue positions, good to the match radius);
      ``center_dir_icrs`` its unit vector;
    * ``rotation_deg`` (position angle of the image +y axis, north through east), ``parity``
      (+1 = not mirrored, conventions of :mod:`dzc.plate`), ``scale_arcsec_per_px``;
    * ``img_idx`` ⇄ ``catalog_row`` (rows of ``Catalog.stars``), ``catalog_id``, ``ref_stars``
      (the matched catalogue records) and ``ref_dirs_icrs`` (their directions at the epoch);
    * ``log10_false_match_probability``: identify's, plus log10 of ``n_hypotheses`` (the
      pattern hypotheses tried);
    * ``identification``: the :class:`dzc.identify.Identification` of the verifying local
      identification (its ``ref_idx`` index ``ref_stars``' source window) and ``transform``.

    Always: ``time_s`` (wall time), ``index_radius_deg``, ``n_image``, ``n_pattern_stars_used``,
    ``n_candidates`` (pattern hits), ``n_verified`` (hits given to identify).
    """

    ok: bool
    reason: str
    ra_deg: float = float("nan")
    dec_deg: float = float("nan")
    center_dir_icrs: np.ndarray | None = None
    rotation_deg: float = float("nan")
    parity: int = 0
    scale_arcsec_per_px: float = float("nan")
    img_idx: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    catalog_row: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    catalog_id: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    ref_stars: np.ndarray | None = None
    ref_dirs_icrs: np.ndarray | None = None
    log10_false_match_probability: float = 0.0
    n_hypotheses: int = 0
    identification: Identification | None = None
    transform: RoughTransform | None = None
    time_s: float = 0.0
    index_radius_deg: float = float("nan")
    n_image: int = 0
    n_pattern_stars_used: int = 0
    n_candidates: int = 0
    n_verified: int = 0
    epoch_jyear: float | None = None

    def summary(self) -> dict:
        """JSON-ready summary."""
        return {
            "ok": self.ok, "reason": self.reason, "ra_deg": self.ra_deg, "dec_deg": self.dec_deg,
            "rotation_deg": self.rotation_deg, "parity": self.parity,
            "scale_arcsec_per_px": self.scale_arcsec_per_px, "matches": self.n_matched,
            "log10_false_match_probability": self.log10_false_match_probability,
            "hypotheses": self.n_hypotheses, "candidates": self.n_candidates, "verified": self.n_verified,
            "image_stars": self.n_image, "index_radius_deg": self.index_radius_deg, "time_s": self.time_s,
            "epoch_jyear": self.epoch_jyear,
        }


# --------------------------------------------------------------------------- the solver

_ROW_LOOKUP: dict = {}


def _catalog_rows(cat: Catalog, catalog_id: np.ndarray) -> np.ndarray:
    key = id(cat)
    hit = _ROW_LOOKUP.get(key)
    if hit is None or hit[0] is not cat:
        ids = np.asarray(cat.stars["catalog_id"])
        o = np.argsort(ids, kind="stable")
        hit = (cat, ids[o], o)
        _ROW_LOOKUP.clear()
        _ROW_LOOKUP[key] = hit
    _, sid, o = hit
    pos = np.clip(np.searchsorted(sid, catalog_id), 0, max(len(sid) - 1, 0))
    return o[pos]


def _check_input(xy_px, flux, scale_rad_per_px, center_px, shape):
    xy, fl = check_image_stars(xy_px, flux, "blind_identify")
    cp = check_scale_and_center(scale_rad_per_px, center_px, "blind_identify")
    sh = tuple(int(s) for s in np.asarray(shape).reshape(-1))
    if len(sh) != 2 or min(sh) <= 0:
        raise SolveError(f"blind_identify: shape must be (ny, nx), got {shape!r}")
    return xy, np.where(np.isfinite(fl), fl, -np.inf), float(scale_rad_per_px), cp, sh


def _fit_pattern(u4: np.ndarray, v4: np.ndarray):
    """Similarity from image-plane offsets ``u4`` (4, 2; radians about center_px) to catalogue
    directions ``v4`` (4, 3): returns (direction of center_px, a, flip, max residual (rad))."""
    t = v4.sum(axis=0)
    t /= np.linalg.norm(t)
    best = None
    for flip in (1, -1):
        z = (u4[:, 0] + 1j * flip * u4[:, 1])[None, :]
        tt = t
        for _ in range(3):
            zeta, _ = gnomonic(v4, tt)
            w = (zeta[:, 0] + 1j * zeta[:, 1])[None, :]
            a, b = similarity_from_points(z, w)
            res = float(np.max(np.abs(w - (a[:, None] * z + b[:, None]))))
            tt = gnomonic_inverse(np.array([[b[0].real, b[0].imag]]), tt)[0]
        if best is None or res < best[3]:
            best = (tt, complex(a[0]), flip, res)
    return best


#: fewest image stars for a blind identification
MIN_BLIND_STARS = 8


def blind_identify(xy_px, flux, *, scale_rad_per_px: float, center_px, shape, catalog=None,
                   epoch_jyear: float | None = None, fov_deg: float | None = None, index: BlindIndex | None = None,
                   scale_tolerance: float = 0.03, max_image_stars: int = 14, max_log10_fmp: float = -9.0,
                   ratio_tolerance: float = 0.002, centroid_error_px: float = 1.0, max_verify: int = 40,
                   circle_shift: float = 0.3, time_limit_s: float = 20.0, cache_dir=None) -> BlindResult:
    """Identify a frame's stars without an approximate position.

    Parameters
    ----------
    xy_px : array (N, 2)
        Image star positions (pixels, origin 0, x = column, y = row); spurious detections and
        missing stars are expected.
    flux : array (N,)
        Larger = brighter (used for ranking only; NaN = faintest).
    scale_rad_per_px : float
        Approximate plate scale (rad/px), e.g. pixel size / focal length; ±``scale_tolerance``.
    center_px : (x, y)
        The pixel whose direction identify's model refers to (normally the sensor centre).
    shape : (ny, nx)
        Image size (pixels): sets the field and its area.
    catalog : Catalog, path or None
        The catalogue (None = the embedded default store).
    epoch_jyear : float, optional
        Julian epoch (TDB) of the frame: the verifying catalogue stars are propagated to it
        (:func:`dzc.catalog.position_at_epoch`); default: the catalogue's epochs.
    fov_deg : float, optional
        Field size (deg) that selects the index bucket (see :func:`index_radius_for_field_deg`);
        default: the frame's shorter side, ``min(shape) · scale``.
    index : BlindIndex, optional
        Use this index instead of the cached one of the bucket (it must come from ``catalog``).
    scale_tolerance : float
        Allowed relative error of the scale in the pattern match (0.03 = 3 %).
    max_image_stars : int
        The brightest image stars in the index circle whose 4-subsets are looked up.
    max_log10_fmp : float
        Acceptance: log10 of the false-match probability (identify's × hypotheses) must be ≤ this.
    ratio_tolerance, centroid_error_px : float
        Tolerance of the pattern code: ``ratio_tolerance`` + 2 · ``centroid_error_px`` / (the
        pattern's largest separation in pixels).
    max_verify : int
        At most this many hits are given to identify.
    circle_shift : float
        After the circle about the frame centre, 8 circles shifted by this × R are tried
        (0 = only the central one).
    time_limit_s : float
        Give up (``ok=False``) after about this much search time, counted as this thread's CPU
        time, so that the answer does not depend on how busy the machine is; the index's build
        or load and the first call's compilation of the lookup kernel do not count (solved
        frames take 0.02-0.3 s, so the limit only bounds hopeless frames).
    cache_dir : path, optional
        Where the index is cached (default ``$DZC_CACHE_DIR`` or ``~/.cache/dzc``).

    Returns :class:`BlindResult`, ``ok=False`` with a one-line ``reason`` when nothing is
    verified (never a guess); raises :class:`dzc.errors.SolveError` for malformed input.
    """
    t_start = time.perf_counter()
    xy, fl, scale, cpx, (ny, nx) = _check_input(xy_px, flux, scale_rad_per_px, center_px, shape)
    if len(xy) < MIN_BLIND_STARS:
        res = BlindResult(False, f"only {len(xy)} image stars (blind identification needs ≥ {MIN_BLIND_STARS})")
    else:
        cat = _open_catalog(catalog)
        index = _frame_index(cat, index, (ny, nx), scale, fov_deg, cache_dir)
        settings = _Settings(scale_tolerance, max_image_stars, max_log10_fmp, ratio_tolerance,
                             2.0 * centroid_error_px * scale, max_verify, circle_shift, time_limit_s)
        res = _search(_Frame.of(xy, fl, scale, cpx, (ny, nx)), cat, index, epoch_jyear, settings)
    res.time_s = time.perf_counter() - t_start
    res.n_image = len(xy)
    res.epoch_jyear = epoch_jyear
    return res


def _frame_index(cat: Catalog, index, shape, scale: float, fov_deg, cache_dir) -> BlindIndex:
    """The given ``index``, else the cached one of the frame's bucket; a :class:`SolveError`
    when its fields do not fit the frame."""
    short_deg = math.degrees(min(shape) * scale)
    if index is None:
        radius = index_radius_for_field_deg(short_deg if fov_deg is None else fov_deg)
        index = BlindIndex.open(cat, radius_deg=radius, cache_dir=cache_dir)
    if index.radius_deg > 0.5 * short_deg * 1.001:
        raise SolveError(f"blind_identify: the index radius {index.radius_deg}° does not fit the "
                         f"{short_deg:.3g}° frame")
    return index


class _Settings(NamedTuple):
    """:func:`blind_identify`'s search settings (``eps_abs_rad``: the code tolerance's centroid
    term, 2 · centroid_error_px in radians)."""

    scale_tolerance: float
    max_image_stars: int
    max_log10_fmp: float
    ratio_tolerance: float
    eps_abs_rad: float
    max_verify: int
    circle_shift: float
    time_limit_s: float


@dataclass
class _Frame:
    """The image stars of one :func:`blind_identify` call: positions, fluxes (NaN → −inf), the
    nominal scale, ``center_px``, ``shape`` and derived: the frame centre (pixels), the
    offsets from center_px ``u_all`` (radians), the directions about the frame centre as if it
    were the pole, the brightest 40 stars ``q_idx`` of the quick check and the half diagonal."""

    xy: np.ndarray
    flux: np.ndarray
    scale: float
    center_px: np.ndarray
    shape: tuple
    frame_center_px: np.ndarray
    u_all: np.ndarray
    img_dirs: np.ndarray
    q_idx: np.ndarray
    half_diag_rad: float

    @classmethod
    def of(cls, xy, flux, scale, cpx, shape) -> "_Frame":
        ny, nx = shape
        fc = np.array([(nx - 1) / 2.0, (ny - 1) / 2.0])
        img_dirs = gnomonic_inverse((xy - fc) * scale, np.array([0.0, 0.0, 1.0]))
        q_idx = np.argsort(-flux, kind="stable")[:min(len(xy), 40)]
        return cls(xy, flux, scale, cpx, (ny, nx), fc, (xy - cpx) * scale, img_dirs, q_idx,
                   0.5 * math.hypot(nx, ny) * scale)


@dataclass
class _Progress:
    """The count of the search: pattern hits tried (``n_candidates``) and verified, the
    (centre, a, flip) of the verified ones, the best refused verification, why it stopped."""

    n_pattern_stars_used: int = 0
    n_candidates: int = 0
    n_verified: int = 0
    tried: list = field(default_factory=list)
    best_fail: BlindResult | None = None
    last_reason: str = "no pattern hit was confirmed by the stars around it"
    stopped: bool = False


def _circle_shifts(circle_shift: float, R: float) -> list:
    """Centres (standard coordinates about the frame centre, radians) of the image circles of
    the index radius R: the frame centre first, then 8 shifted by ``circle_shift`` · R (the
    part beyond the frame acts like lost stars): each one meets other index fields, i.e.
    other sets of brightest stars."""
    if circle_shift <= 0:
        return [(0.0, 0.0)]
    return [(0.0, 0.0)] + [(math.cos(a) * circle_shift * R, math.sin(a) * circle_shift * R)
                           for a in np.radians(np.arange(0, 360, 45))]


def _hits_of_circle(frame: _Frame, index: BlindIndex, settings: _Settings, shift):
    """The brightest image stars in the circle about ``shift``, their 4-subsets (brightest
    first) and the subsets' hits in the pattern table (None for fewer than 4 stars)."""
    R = math.radians(index.radius_deg)
    cdir = gnomonic_inverse(np.array([shift]), np.array([0.0, 0.0, 1.0]))[0]
    inc = np.flatnonzero(frame.img_dirs @ cdir >= math.cos(R))
    bright = inc[np.argsort(-frame.flux[inc], kind="stable")][:settings.max_image_stars]
    if len(bright) < 4:
        return bright, None, None
    combos = _combos_brightest_first(len(bright))
    hits, _ = _lookup_kernel(np.ascontiguousarray(frame.img_dirs[bright]), combos, index.star_dirs_icrs,
                             index.patterns, index.bucket_starts, index.hash_bits, index.bin_width, _KEY_BITS,
                             settings.ratio_tolerance, settings.eps_abs_rad, 0.03, settings.scale_tolerance,
                             0.15 * R, _PAIRS, _PERMS, _PAIR_INDEX)
    return bright, combos, hits


def _search(frame: _Frame, cat: Catalog, index: BlindIndex, epoch_jyear, settings: _Settings) -> BlindResult:
    """The pattern hits of the image circles in turn, each checked and verified: the first
    accepted identification, else the best refused one (or why nothing was verified)."""
    shifts = _circle_shifts(settings.circle_shift, math.radians(index.radius_deg))
    base = dict(index_radius_deg=index.radius_deg)
    first = _hits_of_circle(frame, index, settings, shifts[0])  # compiles the lookup kernel on a process' first call
    # the limit is the search's CPU time (not the index's build or load, nor the compilation):
    # wall-clock time would make a frame's identification depend on the machine's load
    t_search = time.thread_time()
    progress = _Progress(n_pattern_stars_used=len(first[0]))
    if len(first[0]) < 4:
        return BlindResult(False, f"only {len(first[0])} image stars within {index.radius_deg:g}° of the "
                                  f"frame centre (need ≥ 4)", **base)
    for ic, shift in enumerate(shifts):
        bright, combos, hits = first if ic == 0 else _hits_of_circle(frame, index, settings, shift)
        if hits is None or not len(hits):
            continue
        for h in range(len(hits)):
            if time.thread_time() - t_search > settings.time_limit_s:
                progress.last_reason = f"time limit of {settings.time_limit_s:g} s reached"
                progress.stopped = True
                break
            found = _try_hit(frame, cat, index, epoch_jyear, settings, progress, bright[combos[hits[h, 0]]], hits[h])
            if found is not None:
                return found
            if progress.stopped:
                break
        if progress.stopped:
            break
    return _refusal(progress, len(shifts), index.radius_deg)


def _refusal(progress: _Progress, n_circles: int, radius_deg: float) -> BlindResult:
    """The result when no hit was accepted: the best refused verification, else the reason."""
    counts = dict(n_verified=progress.n_verified, n_candidates=progress.n_candidates,
                  n_pattern_stars_used=progress.n_pattern_stars_used)
    if progress.best_fail is not None:
        for k, v in counts.items():
            setattr(progress.best_fail, k, v)
        return progress.best_fail
    if progress.n_candidates == 0:
        return BlindResult(False, f"no catalogue pattern matches the brightest image stars "
                                  f"({n_circles} circles of {radius_deg:g}°)",
                           n_pattern_stars_used=progress.n_pattern_stars_used, index_radius_deg=radius_deg)
    return BlindResult(False, f"{progress.last_reason} ({progress.n_candidates} pattern hits, "
                              f"{progress.n_verified} verified)", index_radius_deg=radius_deg, **counts)


def _try_hit(frame: _Frame, cat: Catalog, index: BlindIndex, epoch_jyear, settings: _Settings,
             progress: _Progress, combo: np.ndarray, hit: np.ndarray) -> BlindResult | None:
    """One pattern hit (image stars ``combo`` ⇄ a catalogue pattern): the similarity it implies,
    a quick count of coincidences, then the local identification about its centre.  Returns
    the accepted result, or None (``progress`` updated)."""
    progress.n_candidates += 1
    pat = index.patterns[hit[1]].astype(np.int64)
    v4 = index.star_dirs_icrs[pat[hit[2:6]]]
    c1, a, flip, res4 = _fit_pattern(frame.u_all[combo], v4)
    if abs(abs(a) - 1.0) > settings.scale_tolerance + 0.01:
        return None
    R = math.radians(index.radius_deg)
    # a hit at a place (and orientation) already verified: skip
    if any(f_old == flip and float(angle_between_rad(c1, c_old)) < 0.02 * R and abs(a / a_old - 1) < 0.02
           for c_old, a_old, f_old in progress.tried):
        return None
    quick = _quick_check(frame, cat, settings, R, c1, a, flip, res4, combo)
    if quick is None:
        return None
    refs, ref_dirs, r_q = quick
    # full verification by the local identification with the hit as the prior
    progress.tried.append((c1, a, flip))
    progress.n_verified += 1
    if epoch_jyear is not None:
        ra_e, dec_e = position_at_epoch(refs, float(epoch_jyear))
        ref_dirs = radec_to_dir(ra_e, dec_e)
    max_off = max(5.0 * r_q, 0.02 * frame.half_diag_rad)
    ident = identify(frame.xy, frame.flux, ref_dirs, refs["mag"], center_dir=c1, scale_rad_per_px=frame.scale * abs(a),
                     center_px=frame.center_px, max_offset_rad=max_off, shape=frame.shape)
    return _verdict(frame, cat, index, settings, progress, refs, ref_dirs, ident)


def _quick_check(frame: _Frame, cat: Catalog, settings: _Settings, R: float, c1, a, flip, res4, combo):
    """Coincidences of the brightest image stars with catalogue stars under the hit's
    similarity (centre ``c1``, ``a``, ``flip``; ``res4`` its residual on the pattern): the
    catalogue stars about ``c1`` (brightest first), their directions and the coincidence radius
    when at least 8 coincide and chance would hardly do that (10⁻⁵); else None."""
    u_all, half_diag, scale, n_q = frame.u_all, frame.half_diag_rad, frame.scale, len(frame.q_idx)
    ra_c, dec_c = dir_to_radec(c1)
    r_cone = half_diag * (1.0 + settings.scale_tolerance) * 1.05 + 0.05 * R
    refs = cat.query_cone(float(ra_c), float(dec_c), math.degrees(r_cone))
    if len(refs) < 4:
        return None
    refs = refs[np.argsort(np.where(np.isfinite(refs["mag"]), refs["mag"], np.inf), kind="stable")]
    ref_dirs = radec_to_dir(refs["ra_deg"], refs["dec_deg"])
    zeta, _ = gnomonic(ref_dirs, c1)
    n_ref_q = min(len(refs), max(3 * n_q, 60))
    size4 = float(np.max(np.abs(u_all[combo] - u_all[combo].mean(axis=0)))) + 1e-12
    r_q = float(np.clip(3.0 * res4 * half_diag / size4 + 3.0 * scale, 3.0 * scale, 0.03 * half_diag))
    z = u_all[frame.q_idx, 0] + 1j * flip * u_all[frame.q_idx, 1]
    w = a * z
    dist, _j = cKDTree(zeta[:n_ref_q]).query(np.column_stack([w.real, w.imag]), distance_upper_bound=r_q)
    n_hit = int(np.count_nonzero(np.isfinite(dist)))
    p_q = -math.expm1(-(n_ref_q / (math.pi * r_cone**2)) * math.pi * r_q**2)
    if n_hit < 8 or log10_binom_sf(n_hit, n_q, p_q) > -5.0:
        return None
    return refs, ref_dirs, r_q


def _verdict(frame: _Frame, cat: Catalog, index: BlindIndex, settings: _Settings, progress: _Progress,
             refs, ref_dirs, ident: Identification) -> BlindResult | None:
    """The accepted result of a verifying identification (its false-match probability times
    the hypotheses tried within ``max_log10_fmp``, its scale within the tolerance); else None,
    the best refusal kept in ``progress`` (which stops after ``max_verify`` verifications)."""
    H = progress.n_candidates
    l10 = (ident.log10_false_match_probability + math.log10(H)) if ident.transform is not None else 0.0
    base = dict(index_radius_deg=index.radius_deg)
    if ident.ok and l10 <= settings.max_log10_fmp:
        tf = ident.transform
        scale_fit = tf.scale_arcsec_per_px / ARCSEC_PER_RAD
        if abs(scale_fit / frame.scale - 1.0) <= settings.scale_tolerance + 0.01:
            cdir = tf.pixel_to_dir(frame.frame_center_px[None, :])[0]
            ra, dec = dir_to_radec(cdir)
            matched = refs[ident.ref_idx]
            return BlindResult(
                True, "ok", ra_deg=float(ra), dec_deg=float(dec), center_dir_icrs=cdir,
                rotation_deg=float(tf.rotation_deg), parity=int(tf.parity),
                scale_arcsec_per_px=float(tf.scale_arcsec_per_px), img_idx=ident.img_idx.astype(np.int64),
                catalog_row=_catalog_rows(cat, matched["catalog_id"]),
                catalog_id=matched["catalog_id"].copy(), ref_stars=matched,
                ref_dirs_icrs=ref_dirs[ident.ref_idx], log10_false_match_probability=float(l10),
                n_hypotheses=H, identification=ident, transform=tf, n_verified=progress.n_verified,
                n_candidates=progress.n_candidates, n_pattern_stars_used=progress.n_pattern_stars_used, **base)
    why = (f"best verified hit: {ident.reason}" if not ident.ok else
           f"best verified hit: false-match probability 10^{l10:.1f} with {H} hypotheses "
           f"(need ≤ 10^{settings.max_log10_fmp:g})")
    if progress.best_fail is None or ident.n_matched > progress.best_fail.identification.n_matched:
        progress.best_fail = BlindResult(False, why, log10_false_match_probability=float(l10), n_hypotheses=H,
                                         identification=ident, **base)
    if progress.n_verified >= settings.max_verify:
        progress.last_reason = f"{progress.n_verified} pattern hits verified in vain"
        progress.stopped = True
    return None
