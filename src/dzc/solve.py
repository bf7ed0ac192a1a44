"""The main job: a session of zenith frames → Φ, Λ, ξ, η with honest uncertainties.

Stages (one way): for every frame (in parallel over processes) read the pixels, extract the
stars, query the catalogue window of paper 000's eq. 16 around the approximate zenith, compute
the stars' apparent directions in ITRS at the frame's epoch, identify.  Then, in the main
process: refraction about the current plumb-line estimate, the plate solution of every frame,
filling of cloud-covered frames from their neighbours (paper 001), the rotation-axis point of
every opposite pair, the tilt correction, the session mean; the refraction is iterated about
the new plumb line (each pass shrinks its error by ~60"/206265").

``solve_session`` is the library call; ``dzc solve`` is a thin CLI over it.
"""
from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__
from .errors import DzcError, SolveError
from .frames import FrameInfo, Session, read_frame_data, read_session
from .zenith import (
    ARCSEC_PER_RAD, axis_covariance, axis_point, deflection_arcsec, joint_adjustment, local_en, lonlat_deg,
    pair_tilt_vector, plumb_line, session_mean, sky_axes, vector_from_lonlat_deg,
)

log = logging.getLogger("dzc.solve")

#: centroid σ floor and per-star atmospheric jitter added in quadrature (arcsec)
SIGMA_FLOOR_ARCSEC = 0.03
#: saturated and blended stars: σ multiplied by this
SATURATED_SIGMA_FACTOR = 3.0
#: upper bound of the constant of refraction R0 (rad; ~60" at sea level and 0 °C)
REFRACTION_CONSTANT_MAX_RAD = 3.0e-4
#: minimum identified stars for a frame's plate solution
MIN_STARS = 8
#: a header (geodetic) position further than this from the solved astronomical one is wrong:
#: ξ, η are not reported (the largest deflections of the vertical on Earth are about 1')
MAX_HEADER_OFFSET_ARCSEC = 120.0


@dataclass(frozen=True)
class SolveSettings:
    """What determines the result besides the frames (hashable: used for caches and the DB)."""

    catalog: str | None = None
    plate_model: str = "affine"
    fill: bool = True
    fill_method: str = "rigorous"            # "rigorous" (through the neighbours' plates) or "paper" (eqs. 7-9)
    eop_file: str | None = None
    allow_eop_extrapolation: bool = False
    approx_lat_deg: float | None = None     # override the headers' approximate position
    approx_lon_deg: float | None = None
    refraction_iterations: int = 2
    blind: bool = True                      # identify blindly when the local identification fails (docs/identify.md)
    defects: str = "auto"                   # defect map: auto | session | cache | off (docs/extract.md)
    dark: str | None = None                 # user calibration frames (docs/calib.md)
    flat: str | None = None
    bias: str | None = None
    bad_pixels: str | None = None

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class FrameWork:
    """Stage-1 output for one frame (picklable; crosses process boundaries)."""

    info: FrameInfo
    stars: np.ndarray                        # dzc.extract.STAR_DTYPE
    status: str = "ok"
    ident: dict = field(default_factory=dict)
    img_idx: np.ndarray | None = None        # matched image stars
    cat: np.ndarray | None = None            # matched catalogue rows (CATALOG_DTYPE)
    dirs: np.ndarray | None = None           # their unrefracted apparent ITRS directions
    sigma_cat_arcsec: np.ndarray | None = None
    approx_zenith: np.ndarray | None = None
    plate0: object | None = None             # first plate solution (refraction about approx_zenith)
    timing_s: dict = field(default_factory=dict)
    extraction: dict = field(default_factory=dict)   # saturation level, masked trails/columns
    approx_site_deg: tuple | None = None     # (lat, lon) replacing a wrong header position (blind identification)


# --------------------------------------------------------------------------- stage 1

def _atmosphere(info: FrameInfo):
    from .apparent import Atmosphere

    if info.has_meteo:
        return Atmosphere(pressure_hpa=info.pressure_hpa, temperature_c=info.temperature_c,
                          relative_humidity=(info.humidity_pct or 0.0) / 100.0), "header"
    atm = Atmosphere.standard(info.site_height_m)
    return atm, f"standard atmosphere at SITEELEV = {info.site_height_m:g} m"


def _approx_position(info: FrameInfo, settings: SolveSettings) -> tuple[float, float]:
    lat = info.site_lat_deg if settings.approx_lat_deg is None else settings.approx_lat_deg
    lon = info.site_lon_deg if settings.approx_lon_deg is None else settings.approx_lon_deg
    return lat, lon


_RESOURCES: dict = {}


def _eop(settings: SolveSettings):
    """The Earth-orientation tables for these settings (loaded once per process)."""
    from .eop import EarthOrientation

    key = ("eop", settings.eop_file, settings.allow_eop_extrapolation)
    if key not in _RESOURCES:
        _RESOURCES[key] = EarthOrientation(eop_file=settings.eop_file, allow_extrapolation=settings.allow_eop_extrapolation)
    return _RESOURCES[key]


def _catalog(settings: SolveSettings):
    """The catalogue store for these settings (memory-mapped once per process)."""
    from .catalog import Catalog

    key = ("catalog", settings.catalog)
    if key not in _RESOURCES:
        _RESOURCES[key] = Catalog.open(settings.catalog)
    return _RESOURCES[key]


def catalog_window_dirs(info: FrameInfo, settings: SolveSettings, catalog=None, eop=None, approx=None):
    """Catalogue stars of the eq. 16 window around the approximate zenith (``approx`` = (lat,
    lon) in degrees, default the settings' or the header's) and their unrefracted apparent ITRS
    directions at the frame's epoch: ``(stars, dirs, fov)``."""
    from .apparent import ApparentPlaces, Site, zenith_radec_deg
    from .fov import field_of_view

    catalog = _catalog(settings) if catalog is None else catalog
    eop = _eop(settings) if eop is None else eop
    lat, lon = _approx_position(info, settings) if approx is None else approx
    fov = field_of_view(pixels_x=info.naxis1, pixels_y=info.naxis2, pixel_size_x_um=info.pixel_size_x_um,
                        pixel_size_y_um=info.pixel_size_y_um, focal_length_mm=info.focal_length_mm, latitude_deg=lat)
    ra0, dec0 = zenith_radec_deg(info.t_mid, lat, lon, eop)
    stars = catalog.query_box(float(ra0), float(dec0), fov.window_lon_deg, fov.window_lat_deg)
    # the observer for the topocentric corrections (diurnal aberration, parallax): the header's
    # site, or the given approximate position when that replaces a wrong header
    site = Site(info.site_lat_deg, info.site_lon_deg, info.site_height_m) if approx is None else \
        Site(float(lat), float(lon), info.site_height_m)
    dirs = ApparentPlaces(info.t_mid, site, eop=eop).directions_itrs(stars) if len(stars) else np.zeros((0, 3))
    return stars, dirs, fov


def _calibration(settings: SolveSettings):
    """The user's calibration frames for these settings (loaded once per process), or None."""
    if not (settings.dark or settings.flat or settings.bias or settings.bad_pixels):
        return None
    key = ("calib", settings.dark, settings.flat, settings.bias, settings.bad_pixels)
    if key not in _RESOURCES:
        from .calib import Calibration

        _RESOURCES[key] = Calibration.load(dark=settings.dark, flat=settings.flat, bias=settings.bias,
                                           bad_pixels=settings.bad_pixels)
    return _RESOURCES[key]


def read_calibrated(info: FrameInfo, settings: SolveSettings, defects=None):
    """A frame's pixels ready for extraction: the user's calibration (dark, flat, bad pixels)
    applied, then the defect map (defect pixels NaN, column/row offsets removed).  Returns
    ``(data, saturation_adu)``; pixels at the header's saturation level (``SATURATE``/``DATAMAX``)
    become NaN when the calibration changes the raw values, so they cannot pass as star light."""
    data = read_frame_data(info.path, info)
    sat = info.saturation_adu
    calib = _calibration(settings)
    if calib is not None:
        raw_sat = (data >= sat) if sat is not None else None
        data, bad = calib.apply(data, info.exptime_s, path=info.path)
        if raw_sat is not None:
            bad = raw_sat if bad is None else (bad | raw_sat)
            sat = None
        if bad is not None and bad.any():
            data[bad] = np.nan
    if defects:
        data = defects.apply(data, path=info.path)
    return data, sat


def process_frame(info: FrameInfo, settings: SolveSettings, catalog=None, eop=None, defects=None) -> FrameWork:
    """Stage 1 for one frame: pixels → stars → identified catalogue stars (no plate yet).
    ``defects``: the session's :class:`dzc.defects.DefectMap` (applied before extraction)."""
    from .extract import extract

    t0 = time.perf_counter()
    data, sat = read_calibrated(info, settings, defects)
    t1 = time.perf_counter()
    stars, xinfo = extract(data, saturation_adu=sat, return_info=True)
    del data
    t2 = time.perf_counter()
    work = FrameWork(info=info, stars=stars)
    work.timing_s = {"read": t1 - t0, "extract": t2 - t1}
    work.extraction = {"saturation_adu": xinfo.saturation_adu if math.isfinite(xinfo.saturation_adu) else None,
                       "fwhm_px": xinfo.fwhm_px, "noise_adu": xinfo.noise_adu,
                       "masked_lines": [{"x_px": ln[0], "y_px": ln[1], "dx": ln[2], "dy": ln[3], "half_width_px": ln[4]}
                                        for ln in xinfo.lines]}
    identify_frame(work, settings, catalog, eop)
    if work.status == "ok":   # the first plate here, in parallel; the main process refines it
        t3 = time.perf_counter()
        work.plate0 = _fit(work, work.approx_zenith, settings.plate_model)
        work.timing_s["plate"] = time.perf_counter() - t3
    return work


def identify_frame(work: FrameWork, settings: SolveSettings, catalog=None, eop=None) -> FrameWork:
    """Local star identification (paper 000) of a frame's extracted stars around the approximate
    zenith of ``settings`` (or the header's SITELAT/SITELONG); fills ``work`` in place."""
    from .catalog import sigma_pos_mas_at
    from .extract import FLAG_SUSPECT
    from .identify import identify

    info, stars = work.info, work.stars
    t2 = time.perf_counter()
    work.status, work.img_idx, work.cat, work.dirs = "ok", None, None, None
    good = (stars["flags"] & FLAG_SUSPECT) == 0
    if good.sum() < MIN_STARS:
        work.status = f"dropped: only {int(good.sum())} stars detected (clouds? need {MIN_STARS})"
        return work
    cat, dirs, fov = catalog_window_dirs(info, settings, catalog, eop)
    lat, lon = _approx_position(info, settings)
    zen = vector_from_lonlat_deg(lon, lat)
    work.approx_zenith = zen
    if len(cat) < MIN_STARS:
        work.status = f"dropped: only {len(cat)} catalogue stars in the identification window"
        return work
    t3 = time.perf_counter()
    gi = np.flatnonzero(good)
    xy = np.c_[stars["x_px"][gi], stars["y_px"][gi]]
    scale = math.atan(info.pixel_size_x_um * 1e-3 / info.focal_length_mm)
    res = identify(xy, stars["flux"][gi], dirs, cat["mag"], center_dir=zen, scale_rad_per_px=scale,
                   center_px=np.array(info.center_px), max_offset_rad=math.radians(max(fov.approx_max_lat_error_deg, 0.5)),
                   shape=info.shape)
    t4 = time.perf_counter()
    work.timing_s.update(catalog=t3 - t2, identify=t4 - t3)
    blind = None
    if not res.ok and settings.blind:
        # no prior: the whole-sky index gives the frame's direction, the local identification
        # (paper 000) is then run again about it
        blind, res2, cat2, dirs2, zen2 = _identify_blind(work, settings, xy, stars["flux"][gi], scale, catalog, eop)
        work.timing_s["blind"] = time.perf_counter() - t4
        if res2 is not None and res2.ok:
            res, cat, dirs, zen = res2, cat2, dirs2, zen2
            work.approx_zenith = zen
    work.ident = res.summary()
    if blind is not None:
        work.ident["blind"] = blind
    if not res.ok:
        work.status = f"dropped: identification failed ({res.reason})"
        return work
    work.img_idx = gi[np.asarray(res.img_idx)]
    ridx = np.asarray(res.ref_idx)
    work.cat = cat[ridx]
    work.dirs = dirs[ridx]
    epoch_jyear = info.t_mid.tt.jyear
    work.sigma_cat_arcsec = np.asarray(sigma_pos_mas_at(work.cat, epoch_jyear), float) / 1000.0
    return work


def _identify_blind(work: FrameWork, settings: SolveSettings, xy, flux, scale_rad_per_px, catalog, eop):
    """Blind identification of a frame (dzc.blind) and, when it succeeds, the local
    identification about the zenith it implies.  Returns ``(blind summary, identification or
    None, catalogue window, its directions, approximate zenith)``."""
    from .apparent import ApparentPlaces, Site
    from .blind import blind_identify
    from .catalog import CATALOG_DTYPE
    from .identify import identify

    info = work.info
    catalog = _catalog(settings) if catalog is None else catalog
    eop = _eop(settings) if eop is None else eop
    try:
        br = blind_identify(xy, flux, scale_rad_per_px=scale_rad_per_px, center_px=np.array(info.center_px),
                            shape=info.shape, catalog=catalog, epoch_jyear=float(info.t_mid.tt.jyear))
    except DzcError as exc:
        return {"ok": False, "reason": exc.message}, None, None, None, None
    summary = br.summary()
    if not br.ok:
        return summary, None, None, None, None
    # the frame centre's terrestrial direction at the epoch: the approximate zenith (twice: the
    # second time seen from that position rather than the header's)
    star = np.zeros(1, CATALOG_DTYPE)
    star["ra_deg"], star["dec_deg"] = br.ra_deg, br.dec_deg
    star["ref_epoch_jyear"] = br.epoch_jyear if br.epoch_jyear is not None else float(info.t_mid.tt.jyear)
    lat, lon = info.site_lat_deg, info.site_lon_deg
    for _ in range(2):
        zen = ApparentPlaces(info.t_mid, Site(float(lat), float(lon), info.site_height_m), eop=eop).directions_itrs(star)[0]
        lon, lat = lonlat_deg(zen)
    work.approx_site_deg = (float(lat), float(lon))
    summary["zenith_latitude_deg"], summary["zenith_longitude_deg"] = float(lat), float(lon)
    summary["header_offset_deg"] = float(np.degrees(np.arccos(np.clip(
        zen @ vector_from_lonlat_deg(*_approx_position(info, settings)[::-1]), -1.0, 1.0))))
    cat, dirs, fov = catalog_window_dirs(info, settings, catalog, eop, approx=(float(lat), float(lon)))
    if len(cat) < MIN_STARS:
        return summary, None, None, None, None
    res = identify(xy, flux, dirs, cat["mag"], center_dir=zen, scale_rad_per_px=scale_rad_per_px,
                   center_px=np.array(info.center_px), max_offset_rad=math.radians(max(fov.approx_max_lat_error_deg, 0.5)),
                   shape=info.shape)
    return summary, res, cat, dirs, zen


def run_frame(info: FrameInfo, settings: SolveSettings, catalog=None, eop=None, defects=None) -> FrameWork:
    """:func:`process_frame`, with a frame's own problems (an unreadable file, too few stars, a
    failed identification) turned into a dropped frame; problems of the whole session (the
    catalogue, the Earth-orientation table) still raise.  The same in every execution path."""
    from .errors import CatalogError, EOPError

    try:
        return process_frame(info, settings, catalog, eop, defects)
    except (CatalogError, EOPError):
        raise
    except DzcError as exc:
        return FrameWork(info=info, stars=_empty_stars(), status=f"dropped: {exc.message}")


def _process_frame_job(args):
    info, settings, defects = args
    return run_frame(info, settings, defects=defects)


def _outliers_job(args):
    """A frame's defect candidates (dzc.defects.frame_outliers) after the user's calibration, or
    None when the frame cannot be read (it is dropped later, with its reason)."""
    from .defects import frame_outliers

    info, settings = args
    try:
        data, _ = read_calibrated(info, settings)
        return frame_outliers(data)
    except DzcError:
        return None


def _empty_stars():
    from .extract import STAR_DTYPE

    return np.zeros(0, STAR_DTYPE)


# --------------------------------------------------------------------------- stage 2

@dataclass
class FramePlate:
    plate: object | None
    xy: np.ndarray
    dirs: np.ndarray
    weights: np.ndarray
    ids: np.ndarray
    filled: np.ndarray
    status: str


def _star_weights(work: FrameWork, scale_arcsec: float) -> np.ndarray:
    from .extract import FLAG_BLENDED, FLAG_SATURATED

    s = work.stars[work.img_idx]
    sig_px = np.hypot(s["sigma_x_px"], s["sigma_y_px"]) / math.sqrt(2)
    sig = np.sqrt((sig_px * scale_arcsec) ** 2 + work.sigma_cat_arcsec ** 2 + SIGMA_FLOOR_ARCSEC ** 2)
    sig = np.where(s["flags"] & (FLAG_SATURATED | FLAG_BLENDED), sig * SATURATED_SIGMA_FACTOR, sig)
    return 1.0 / sig ** 2


def _refracted(dirs: np.ndarray, zenith: np.ndarray, info: FrameInfo) -> np.ndarray:
    from .apparent import refract

    atm, _ = _atmosphere(info)
    return refract(dirs, zenith, atm)


def _fit(work: FrameWork, zenith: np.ndarray, plate_model: str, extra=None) -> FramePlate:
    from .plate import fit_plate

    info = work.info
    xy = np.c_[work.stars["x_px"][work.img_idx], work.stars["y_px"][work.img_idx]]
    dirs = _refracted(work.dirs, zenith, info)
    w = _star_weights(work, info.pixel_scale_x_arcsec)
    ids = work.cat["catalog_id"].astype(np.int64)
    filled = np.zeros(len(xy), bool)
    if extra is not None and len(extra["xy"]):
        xy = np.r_[xy, extra["xy"]]
        dirs = np.r_[dirs, _refracted(extra["dirs"], zenith, info)]
        w = np.r_[w, extra["weights"]]
        ids = np.r_[ids, extra["ids"]]
        filled = np.r_[filled, np.ones(len(extra["xy"]), bool)]
    if len(xy) < MIN_STARS:
        return FramePlate(None, xy, dirs, w, ids, filled, f"dropped: only {len(xy)} identified stars")
    try:
        plate = fit_plate(xy, dirs, weights=w, model=plate_model, center_px=np.array(info.center_px),
                          shape=info.shape, tangent=zenith)
    except DzcError as exc:
        return FramePlate(None, xy, dirs, w, ids, filled, f"dropped: plate solution failed ({exc.message})")
    return FramePlate(plate, xy, dirs, w, ids, filled, "ok")


def _pair_solution(fi: FrameWork, fj: FrameWork, pi: FramePlate, pj: FramePlate) -> dict:
    ap = axis_point(pi.plate.pixel_to_dir, pj.plate.pixel_to_dir, fi.info.center_px)
    e, n = local_en(ap.direction)
    B = np.stack([e, n])
    ci = B @ pi.plate.pixel_to_dir_cov(ap.pixel[None])[0] @ B.T
    cj = B @ pj.plate.pixel_to_dir_cov(ap.pixel[None])[0] @ B.T
    cov = axis_covariance(ap, ci, cj)
    tilt = np.zeros(3)
    tilt_ok = fi.info.has_tilt and fj.info.has_tilt
    if tilt_ok:
        ex, ey = sky_axes(pi.plate.pixel_to_dir, ap.pixel)
        tilt = pair_tilt_vector((fi.info.tilt_x_arcsec, fi.info.tilt_y_arcsec),
                                (fj.info.tilt_x_arcsec, fj.info.tilt_y_arcsec), ex, ey)
    u = plumb_line(ap.direction, tilt)
    lon, lat = lonlat_deg(u)
    dt = -tilt * ARCSEC_PER_RAD
    return {
        "frames": [fi.info.name, fj.info.name],
        "astronomical_latitude_deg": lat, "astronomical_longitude_deg": lon,
        "axis_x_px": float(ap.pixel[0]), "axis_y_px": float(ap.pixel[1]),
        "axis_mismatch_arcsec": ap.mismatch_arcsec,
        "tilt_correction_lat_arcsec": float(dt @ n), "tilt_correction_lon_arcsec": float(dt @ e),
        "tilt_available": bool(tilt_ok),
        "formal_sigma_latitude_arcsec": float(math.sqrt(cov[1, 1]) * ARCSEC_PER_RAD),
        "formal_sigma_longitude_arcsec": float(math.sqrt(cov[0, 0]) * ARCSEC_PER_RAD),
        "stars_used": [pi.plate.n_inliers, pj.plate.n_inliers],
        "rms_arcsec": [pi.plate.rms_arcsec, pj.plate.rms_arcsec],
        "_u": u,
    }


# --------------------------------------------------------------------------- the result

@dataclass
class SessionResult:
    data: dict
    works: list = field(default_factory=list, repr=False)
    plates: list = field(default_factory=list, repr=False)
    defect_map: object = field(default=None, repr=False)     # the dzc.defects.DefectMap used (or None)

    def to_dict(self) -> dict:
        return self.data

    @property
    def latitude_deg(self) -> float:
        return self.data["astronomical_latitude_deg"]

    @property
    def longitude_deg(self) -> float:
        return self.data["astronomical_longitude_deg"]


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(o):
    """NaN/inf → None, numpy → Python, recursively (strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_json_atomic(obj: dict, path) -> Path:
    from ._io import atomic_open

    path = Path(path)
    with atomic_open(path, "w", mkdir=True, encoding="utf-8") as fh:
        json.dump(_clean(obj), fh, indent=1, default=_json_default, allow_nan=False)
        fh.write("\n")
    return path


def write_result_json(result: SessionResult | dict, path) -> Path:
    """Write the result JSON (docs/result.md) atomically."""
    return write_json_atomic(result.to_dict() if isinstance(result, SessionResult) else result, path)


def write_identified_csv(result: SessionResult, outdir) -> list[Path]:
    """Per frame the identified (and filled) stars in the papers' table-1 layout:
    ``catalog_id, x, y, lon_deg, lat_deg, residual_arcsec, filled`` (pixel origin 0)."""
    from ._io import atomic_open

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for work, fp in zip(result.works, result.plates):
        if fp is None or fp.plate is None:
            continue
        p = outdir / (Path(work.info.name).name.split(".")[0] + ".csv")
        res = np.hypot(fp.plate.residuals_arcsec[:, 0], fp.plate.residuals_arcsec[:, 1])
        with atomic_open(p, "w", newline="", encoding="utf-8") as fh:
            fh.write(f"# dzc {__version__} identified stars of {work.info.name}; pixel origin 0: centre of the first pixel; lon/lat: apparent terrestrial direction at {work.info.t_mid.isot} UTC\n")
            wr = csv.writer(fh)
            wr.writerow(["catalog_id", "x", "y", "lon_deg", "lat_deg", "residual_arcsec", "filled"])
            for k in range(len(fp.xy)):
                lon, lat = lonlat_deg(fp.dirs[k])
                wr.writerow([int(fp.ids[k]), f"{fp.xy[k, 0]:.4f}", f"{fp.xy[k, 1]:.4f}", f"{lon:.8f}", f"{lat:.8f}",
                             f"{res[k]:.4f}", int(fp.filled[k])])
        written.append(p)
    return written


# --------------------------------------------------------------------------- orchestration

def _stage1(session: Session, settings: SolveSettings, *, executor: Executor | None, workers: int | None,
            cache: dict | None, progress: Callable | None, defect_map=None) -> tuple[list[FrameWork], object]:
    """The per-frame work: (phase A) every frame's defect candidates and the session's defect
    map, (phase B) extraction and identification of every frame with that map applied.
    Returns ``(works, defect_map)``."""
    n = len(session.frames)
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    own = None
    if executor is None and workers > 1 and n >= 3:
        own = executor = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context())
    try:
        defects = defect_map if defect_map is not None else _session_defects(session, settings, executor, cache)
        dkey = defects.digest() if defects is not None else None
        out: list[FrameWork | None] = [None] * n
        todo = []
        for k, info in enumerate(session.frames):
            key = _cache_key(info, settings) + (dkey,)
            if cache is not None and key in cache:
                out[k] = cache[key]
            else:
                todo.append(k)
        done = n - len(todo)
        if progress:
            progress(done, n, "frames")
        if executor is not None and len(todo) > 1:
            futs = {executor.submit(_process_frame_job, (session.frames[k], settings, defects)): k for k in todo}
            from concurrent.futures import as_completed

            for fut in as_completed(futs):
                k = futs[fut]
                out[k] = fut.result()
                done += 1
                if progress:
                    progress(done, n, session.frames[k].name)
        else:
            cat = _catalog(settings)
            eop = _eop(settings)
            for k in todo:
                out[k] = run_frame(session.frames[k], settings, cat, eop, defects)
                done += 1
                if progress:
                    progress(done, n, session.frames[k].name)
    finally:
        if own is not None:
            own.shutdown()
    if cache is not None:
        for k in todo:
            cache[_cache_key(session.frames[k], settings) + (dkey,)] = out[k]
    return out, defects  # type: ignore[return-value]


def learn_defects(frames, settings: SolveSettings | None = None):
    """Build the defect map of these frames (FrameInfo list of one sensor) and keep it as their
    instrument's map for later sessions; returns it, or None when there are too few frames."""
    from . import defects as D

    settings = settings or SolveSettings()
    outs = [_outliers_job((f, settings)) for f in frames]
    outs = [o for o in outs if o is not None and o.shape == frames[0].shape]
    if len(outs) < D.MIN_FRAMES:
        return None
    dm = D.build_defect_map(outs, instrument=D.instrument_key(frames[0]))
    dm.save_cache()
    return dm


def _session_defects(session: Session, settings: SolveSettings, executor: Executor | None, cache: dict | None):
    """The defect map used for this session (docs/extract.md, "Defect map"), or None.

    ``auto``: built from the session's own frames when it has at least
    :data:`dzc.defects.MIN_FRAMES` (and kept as the instrument's map), else the instrument's
    cached map; ``session``: from the session only; ``cache``: the cached map only; ``off``:
    none.  A user's bad-pixel mask (``--bad-pixels``) is applied in any case (by the calibration).
    """
    from . import defects as D

    mode = settings.defects
    if mode not in ("auto", "session", "cache", "off"):
        raise SolveError(f"unknown defect-map mode {mode!r} (choose auto, session, cache or off)")
    if mode == "off":
        return None
    frames = session.frames
    inst = D.instrument_key(frames[0])
    shape = frames[0].shape
    if mode in ("auto", "session") and len(frames) >= D.MIN_FRAMES:
        outs: list = [None] * len(frames)
        todo = []
        for k, info in enumerate(frames):
            key = ("outliers",) + _cache_key(info, settings)
            if cache is not None and key in cache:
                outs[k] = cache[key]
            else:
                todo.append(k)
        jobs = [(frames[k], settings) for k in todo]
        got = list(executor.map(_outliers_job, jobs)) if executor is not None and len(jobs) > 1 else [_outliers_job(j) for j in jobs]
        for k, o in zip(todo, got):
            outs[k] = o
            if cache is not None and o is not None:
                cache[("outliers",) + _cache_key(frames[k], settings)] = o
        outs = [o for o in outs if o is not None and o.shape == shape]
        if len(outs) >= D.MIN_FRAMES:
            dm = D.build_defect_map(outs, instrument=inst)
            if mode == "auto":
                dm.save_cache()
            return dm
    if mode in ("auto", "cache"):
        dm = D.load_cached(inst, shape)
        if dm is not None:
            return dm
    return D.DefectMap.empty(shape, "none", inst)


def _mp_context():
    """Start method of the frame workers: ``fork`` where the platform offers it safely (Linux), so
    that scripts without an ``if __name__ == "__main__"`` guard, notebooks and ``python -`` work;
    ``spawn`` elsewhere (macOS, Windows)."""
    import multiprocessing as mp
    import sys

    if sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods():
        return mp.get_context("fork")
    return mp.get_context("spawn")


def _cache_key(info: FrameInfo, settings: SolveSettings):
    st = info.path.stat()
    return (str(info.path.resolve()), st.st_mtime_ns, st.st_size, settings.catalog, settings.approx_lat_deg,
            settings.approx_lon_deg, settings.eop_file, settings.allow_eop_extrapolation, settings.plate_model,
            settings.dark, settings.flat, settings.bias, settings.bad_pixels, settings.defects, settings.blind)


def _fill_extras(works: list[FrameWork], plates: list[FramePlate], session: Session, warnings: list[str],
                 method: str = "rigorous", eop=None) -> dict[int, dict]:
    """Paper 001: for frames that need it, predict their missing stars from the two neighbours
    (the frames before and after in time), through the paper's 4-parameter trajectory or the
    rigorous predictor (the neighbours' plates, encoder turn and Earth rotation)."""
    from . import fill as fillmod
    from .apparent import ApparentPlaces, Site

    extras: dict[int, dict] = {}
    ok = [k for k, p in enumerate(plates) if p.plate is not None]

    def frame_dict(j):
        obs = ~plates[j].filled
        return {"ids": plates[j].ids[obs], "xy": plates[j].xy[obs], "plate": plates[j].plate,
                "rotation_deg": works[j].info.rotation_deg, "t_mid": works[j].info.t_mid}

    for k in ok:
        w = works[k]
        nbrs = [j for j in (k - 1, k + 1) if j in ok]
        if not nbrs:
            continue
        tgt = frame_dict(k)
        tgt.pop("plate")
        nb = [frame_dict(j) for j in nbrs]
        size = (w.info.naxis1, w.info.naxis2)
        need, reason, _ = fillmod.needs_filling(tgt["ids"], tgt["xy"], nb, size)
        if not need:
            continue
        use = method if (method == "paper" or len(nbrs) == 2) else "paper"
        try:
            fr = fillmod.fill_frame(tgt, nb, size=size, center=w.info.center_px, method=use)
        except DzcError as exc:
            warnings.append(f"{w.info.name}: {reason}; filling failed ({exc.message})")
            continue
        new = np.asarray(fr.filled, bool)
        if not new.any():
            continue
        ids, xy, sig_px = np.asarray(fr.ids)[new], np.asarray(fr.xy)[new], np.asarray(fr.sigma_px, float)[new]
        # the filled stars' catalogue rows, and their directions at this frame's epoch
        rows = {}
        for j in nbrs:
            for r in works[j].cat:
                rows[int(r["catalog_id"])] = r
        keep = [i for i, cid in enumerate(ids) if int(cid) in rows]
        if not keep:
            continue
        ids, xy, sig_px = ids[keep], xy[keep], sig_px[keep]
        cat = np.array([rows[int(c)] for c in ids], dtype=works[nbrs[0]].cat.dtype)
        info = w.info
        site = Site(info.site_lat_deg, info.site_lon_deg, info.site_height_m) if w.approx_site_deg is None else \
            Site(w.approx_site_deg[0], w.approx_site_deg[1], info.site_height_m)
        dirs = ApparentPlaces(info.t_mid, site, eop=eop).directions_itrs(cat)
        sig_arcsec = np.hypot(np.where(np.isfinite(sig_px), sig_px, 0.3), 0.05) * info.pixel_scale_x_arcsec
        extras[k] = {"xy": xy, "dirs": dirs, "ids": ids.astype(np.int64), "weights": 1.0 / sig_arcsec ** 2}
        warnings.append(f"{info.name}: {reason}; filled {len(ids)} stars from {' and '.join(works[j].info.name for j in nbrs)} ({use} predictor)")
    return extras


def solve_session(source, *, catalog: str | None = None, plate_model: str = "affine", fill: bool = True,
                  fill_method: str = "rigorous",
                  progress: Callable | None = None, cache: dict | None = None, executor: Executor | None = None,
                  workers: int | None = None, eop_file: str | None = None, allow_eop_extrapolation: bool = False,
                  approx_lat_deg: float | None = None, approx_lon_deg: float | None = None,
                  blind: bool = True, defects: str = "auto", dark=None, flat=None, bias=None, bad_pixels=None,
                  defect_map=None, settings: SolveSettings | None = None) -> SessionResult:
    """Solve a session (a folder of frames, or a list of files) for the plumb line.

    Returns a :class:`SessionResult` whose ``to_dict()`` is the JSON of docs/result.md.  Raises a
    :class:`~dzc.errors.DzcError` (one line: file and cause) when no position can be determined.
    ``cache`` (a dict kept by the caller, e.g. ``dzc watch``) keeps the per-frame work between
    calls; ``executor`` runs the per-frame work (default: a process pool over ``workers`` cores).
    ``defects``: the defect map (``auto``: from the session's frames, else the instrument's
    cached one; ``session``, ``cache``, ``off``); ``dark``, ``flat``, ``bias``, ``bad_pixels``:
    the user's calibration files (docs/calib.md); ``defect_map``: a :class:`dzc.defects.DefectMap`
    to use as it is (``dzc watch`` keeps the one of its first solution), instead of ``defects``.
    """
    t_start = time.perf_counter()
    if settings is None:
        settings = SolveSettings(catalog=None if catalog is None else str(catalog), plate_model=plate_model, fill=fill,
                                 fill_method=fill_method,
                                 eop_file=None if eop_file is None else str(eop_file),
                                 allow_eop_extrapolation=allow_eop_extrapolation,
                                 approx_lat_deg=approx_lat_deg, approx_lon_deg=approx_lon_deg, blind=blind, defects=defects,
                                 dark=None if dark is None else str(dark), flat=None if flat is None else str(flat),
                                 bias=None if bias is None else str(bias),
                                 bad_pixels=None if bad_pixels is None else str(bad_pixels))
    from .plate import MODELS

    if settings.fill_method not in ("paper", "rigorous"):
        raise SolveError(f"unknown filling method {settings.fill_method!r} (choose paper or rigorous)")
    if settings.plate_model not in MODELS:
        raise SolveError(f"unknown plate model {settings.plate_model!r} (choose from {', '.join(MODELS)})")
    session = read_session(source, require_pairs=True)
    warnings = list(session.warnings)
    calib = _calibration(settings)
    if calib is not None and calib.shape is not None and tuple(calib.shape) != session.frames[0].shape:
        name = next(iter(calib.paths.values()), None)
        raise SolveError(f"calibration is {calib.shape[1]} x {calib.shape[0]} px but the frames are "
                         f"{session.frames[0].naxis1} x {session.frames[0].naxis2} px", name)
    cat = _catalog(settings)
    eop = _eop(settings)
    # refuse early (one clear line) when the epochs are beyond the EOP table
    eop_info = eop.at(session.frames[0].t_mid)
    eop.at(session.frames[-1].t_mid)
    works, defects = _stage1(session, settings, executor=executor, workers=workers, cache=cache, progress=progress,
                             defect_map=defect_map)
    t_stage1 = time.perf_counter()

    # the first vertical: the frames' approximate zeniths (the header's, or a blind solution's)
    zs = [w.approx_zenith for w in works if w.status == "ok" and w.approx_zenith is not None]
    if zs:
        zenith = np.mean(zs, axis=0)
        zenith /= np.linalg.norm(zenith)
    else:
        lat0, lon0 = _approx_position(session.frames[0], settings)
        zenith = vector_from_lonlat_deg(lon0, lat0)
    plates: list[FramePlate | None] = [None] * len(works)
    pair_rows: list[dict] = []
    extras: dict[int, dict] = {}
    mean = None
    for it in range(max(1, settings.refraction_iterations) + 1):
        if it == 0:   # refraction about each frame's approximate zenith: the workers' first plates
            plates = [(w.plate0 if w.plate0 is not None else _fit(w, w.approx_zenith, settings.plate_model))
                      if w.status == "ok" else None for w in works]
        else:
            plates = [(_fit(w, zenith, settings.plate_model, extras.get(k)) if w.status == "ok" else None) for k, w in enumerate(works)]
        if it == 0 and settings.fill:
            fplates = [p if p is not None else FramePlate(None, np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool), "x") for p in plates]
            extras = _fill_extras(works, fplates, session, warnings, settings.fill_method, eop)
            for k in extras:   # refit the filled frames only
                plates[k] = _fit(works[k], works[k].approx_zenith, settings.plate_model, extras[k])
        pair_rows = []
        for i, j in session.pairs:
            pi, pj = plates[i], plates[j]
            if pi is None or pj is None or pi.plate is None or pj.plate is None:
                continue
            pair_rows.append(_pair_solution(works[i], works[j], pi, pj))
        if not pair_rows:
            bad = [(w.info.name, w.status if w.status != "ok" else (plates[k].status if plates[k] else "dropped"))
                   for k, w in enumerate(works)]
            bad = [(nm, st[9:] if st.startswith("dropped: ") else st) for nm, st in bad if st != "ok"]
            where = session.frames[0].path.parent
            if bad:
                raise SolveError(f"no opposite pair could be solved: {len(bad)} of {len(works)} frames dropped, "
                                 f"e.g. {bad[0][0]}: {bad[0][1]}", where)
            raise SolveError("no opposite pair could be solved", where)
        floor = float(np.median([math.hypot(r["formal_sigma_latitude_arcsec"], r["formal_sigma_longitude_arcsec"]) for r in pair_rows]))
        mean = session_mean([r["astronomical_latitude_deg"] for r in pair_rows], [r["astronomical_longitude_deg"] for r in pair_rows],
                            floor_arcsec=floor)
        new_zenith = vector_from_lonlat_deg(mean.lon_deg, mean.lat_deg)
        moved = np.linalg.norm(np.cross(new_zenith, zenith)) * ARCSEC_PER_RAD
        zenith = new_zenith
        # refraction (≤ R0·tan z, R0 < 3e-4 rad) about a vertical off by `moved` shifts the stars by
        # about R0·moved: iterate until that is below 0.1 mas
        if moved * REFRACTION_CONSTANT_MAX_RAD < 1e-4:
            break
    assert mean is not None
    t_stage2 = time.perf_counter()

    # --- formal σ of the mean from the pairs' formal σ (independent pairs)
    used = mean.used
    fl = np.array([r["formal_sigma_latitude_arcsec"] for r in pair_rows])[used]
    fo = np.array([r["formal_sigma_longitude_arcsec"] for r in pair_rows])[used]
    formal_lat = float(math.sqrt(np.sum(fl ** 2)) / len(fl))
    formal_lon = float(math.sqrt(np.sum(fo ** 2)) / len(fo))
    if mean.n_used >= 2:
        sig_lat = max(mean.sigma_lat_arcsec, formal_lat)
        sig_lon = max(mean.sigma_lon_arcsec, formal_lon)
    else:
        sig_lat, sig_lon = formal_lat, formal_lon
        warnings.append("only one opposite pair: σ is the formal σ of its plate solutions, not a scatter")

    # --- joint adjustment of all frames
    ok_frames = [k for k, p in enumerate(plates) if p is not None and p.plate is not None]
    joint = None
    if len(ok_frames) >= 3:
        maps = [plates[k].plate.pixel_to_dir for k in ok_frames]
        tilts = [((works[k].info.tilt_x_arcsec, works[k].info.tilt_y_arcsec) if works[k].info.has_tilt else None) for k in ok_frames]
        try:
            j = joint_adjustment(maps, (pair_rows[0]["axis_x_px"], pair_rows[0]["axis_y_px"]), tilts_arcsec=tilts if all(tilts) else None)
            d_lat = (j.lat_deg - mean.lat_deg) * 3600.0
            d_lon = ((j.lon_deg - mean.lon_deg + 180) % 360 - 180) * 3600.0 * math.cos(math.radians(mean.lat_deg))
            joint = {"astronomical_latitude_deg": j.lat_deg, "astronomical_longitude_deg": j.lon_deg,
                     "sigma_latitude_arcsec": j.sigma_lat_arcsec, "sigma_longitude_arcsec": j.sigma_lon_arcsec,
                     "axis_x_px": float(j.pixel[0]), "axis_y_px": float(j.pixel[1]), "frames": len(ok_frames),
                     "rms_arcsec": j.rms_arcsec,
                     "minus_pair_mean_latitude_arcsec": d_lat, "minus_pair_mean_longitude_arcsec": d_lon}
        except Exception as exc:  # the pair solution stands on its own
            warnings.append(f"joint adjustment failed: {exc}")

    f0 = session.frames[0]
    xi, eta = deflection_arcsec(mean.lat_deg, mean.lon_deg, f0.site_lat_deg, f0.site_lon_deg)
    n_blind = sum(1 for w in works if w.status == "ok" and (w.ident.get("blind") or {}).get("ok"))
    if n_blind:
        warnings.append(f"{n_blind} of {len(works)} frames identified without a prior (blind identification): "
                        "the local identification about the header position failed")
    off_arcsec = math.hypot(xi, eta)
    if off_arcsec > MAX_HEADER_OFFSET_ARCSEC:
        off = f"{off_arcsec / 3600.0:.1f}°" if off_arcsec >= 3600.0 else f"{off_arcsec:.0f}\""
        warnings.append(f"the header position SITELAT/SITELONG is {off} from the astronomical position; ξ, η are "
                        f"not computed (they need a trustworthy geodetic position; no deflection of the vertical "
                        f"on Earth exceeds {MAX_HEADER_OFFSET_ARCSEC:.0f}\")")
        xi = eta = None
    for r, u in zip(pair_rows, used):
        r["used"] = bool(u)
        r.pop("_u", None)
    bad_pairs = [f"{r['frames'][0]}+{r['frames'][1]}" for r in pair_rows if not r["used"]]
    if bad_pairs:
        warnings.append(f"pairs rejected as outliers: {', '.join(bad_pairs)}")
    if not all(f.has_tilt for f in session.frames):
        warnings.append("no TILTX/TILTY in some frames: their pairs are not tilt-corrected")
    meteo_sources = sorted({_atmosphere(f)[1] for f in session.frames})
    if eop_info.predicted if hasattr(eop_info, "predicted") else False:
        warnings.append("UT1 and polar motion are IERS predictions for these epochs: reprocess when final values exist")
    frames_out = []
    for k, w in enumerate(works):
        fp = plates[k]
        frames_out.append(_frame_dict(w, fp))
    dropped = [f"{w.info.name} ({w.status[9:] if w.status.startswith('dropped: ') else w.status})" for w in works if w.status != "ok"]
    if dropped:
        warnings.append(f"frames dropped: {'; '.join(dropped)}")
    used_times = [w.info.t_mid for k, w in enumerate(works) if k in ok_frames]
    from astropy.time import Time

    epoch = Time(np.mean([t.jd for t in used_times]), format="jd", scale="utc").isot if used_times else None
    data = {
        "software_version": __version__,
        "created_utc": Time.now().utc.isot[:19] + "Z",
        "session": str(Path(source) if isinstance(source, (str, os.PathLike)) else session.frames[0].path.parent),
        "pixel_origin": 0,
        "epoch_utc": epoch,
        "astronomical_latitude_deg": mean.lat_deg,
        "astronomical_longitude_deg": mean.lon_deg,
        "sigma_latitude_arcsec": sig_lat,
        "sigma_longitude_arcsec": sig_lon,
        "scatter_sigma_latitude_arcsec": mean.sigma_lat_arcsec,
        "scatter_sigma_longitude_arcsec": mean.sigma_lon_arcsec,
        "pair_std_latitude_arcsec": mean.std_lat_arcsec,
        "pair_std_longitude_arcsec": mean.std_lon_arcsec,
        "formal_sigma_latitude_arcsec": formal_lat,
        "formal_sigma_longitude_arcsec": formal_lon,
        "geodetic_latitude_deg": f0.site_lat_deg,
        "geodetic_longitude_deg": f0.site_lon_deg,
        "geodetic_height_m": f0.site_height_m,
        "xi_arcsec": xi,
        "eta_arcsec": eta,
        "pairs_used": mean.n_used,
        "joint": joint,
        "pairs": pair_rows,
        "frames": frames_out,
        "defects": defects.summary() if defects is not None else {"source": "off"},
        "calibration": _calibration(settings).to_dict() if _calibration(settings) is not None else None,
        "warnings": warnings,
        "catalog": {k: v for k, v in cat.describe().items() if isinstance(v, (str, int, float, bool)) or v is None},
        "eop": {"source": getattr(eop_info, "source", "astropy-iers-data"), "predicted": bool(getattr(eop_info, "predicted", False))},
        "meteo": {"source": "; ".join(meteo_sources)},
        "settings": settings.to_dict(),
        "timing_s": {"total": time.perf_counter() - t_start, "frames": t_stage1 - t_start, "solution": t_stage2 - t_stage1,
                     "per_frame": {k: float(np.sum([w.timing_s.get(k, 0.0) for w in works])) for k in ("read", "extract", "catalog", "identify", "plate")}},
    }
    return SessionResult(data=data, works=works, plates=plates, defect_map=defects)


def _frame_dict(w: FrameWork, fp: FramePlate | None) -> dict:
    from .extract import FLAG_SUSPECT

    info = w.info
    status = w.status if w.status != "ok" else (fp.status if fp is not None else "dropped")
    n_filled = int(fp.filled.sum()) if fp is not None else 0
    d = {
        "file": info.name, "t_mid_utc": info.t_mid.isot, "rotation_deg": info.rotation_deg,
        "naxis1": info.naxis1, "naxis2": info.naxis2,
        "stars_detected": int(np.count_nonzero((w.stars["flags"] & FLAG_SUSPECT) == 0)) if len(w.stars) else 0,
        "stars_identified": int(len(w.img_idx)) if w.img_idx is not None else 0,
        "stars_filled": n_filled,
        "rms_arcsec": fp.plate.rms_arcsec if fp is not None and fp.plate is not None else None,
        "status": status,
        "tilt_x_arcsec": info.tilt_x_arcsec, "tilt_y_arcsec": info.tilt_y_arcsec,
        "identification": w.ident,
        "extraction": w.extraction,
    }
    if fp is not None and fp.plate is not None:
        d["plate"] = fp.plate.summary()
    # columnar star table for plots (vectorised: a few thousand stars per frame)
    n = len(w.stars)
    kind = np.full(n, "unidentified", dtype=object)
    cid = np.full(n, None, dtype=object)
    rxa = np.full(n, np.nan)
    rya = np.full(n, np.nan)
    inla = np.zeros(n, bool)
    if w.img_idx is not None and len(w.img_idx):
        kind[w.img_idx] = "identified"
        cid[w.img_idx] = [int(c) for c in w.cat["catalog_id"]]
        if fp is not None and fp.plate is not None:
            n_obs = int((~fp.filled).sum())
            obs = w.img_idx[:n_obs]
            rxa[obs] = fp.plate.residuals_arcsec[:n_obs, 0]
            rya[obs] = fp.plate.residuals_arcsec[:n_obs, 1]
            inla[obs] = fp.plate.inliers[:n_obs]
    keep = np.flatnonzero((w.stars["flags"] & FLAG_SUSPECT) == 0) if n else np.zeros(0, int)
    xs = w.stars["x_px"][keep].astype(float).tolist()
    ys = w.stars["y_px"][keep].astype(float).tolist()
    kind_l = kind[keep].tolist()
    cid = cid[keep].tolist()
    kind = kind_l
    rx = [float(v) if k == "identified" else None for v, k in zip(rxa[keep], kind_l)]
    ry = [float(v) if k == "identified" else None for v, k in zip(rya[keep], kind_l)]
    inl = inla[keep].tolist()
    if fp is not None and fp.plate is not None and fp.filled.any():
        fidx = np.flatnonzero(fp.filled)
        for k in fidx:
            xs.append(float(fp.xy[k, 0]))
            ys.append(float(fp.xy[k, 1]))
            cid.append(int(fp.ids[k]))
            kind.append("filled")
            rx.append(float(fp.plate.residuals_arcsec[k, 0]))
            ry.append(float(fp.plate.residuals_arcsec[k, 1]))
            inl.append(bool(fp.plate.inliers[k]))
    d["stars"] = {"x_px": xs, "y_px": ys, "catalog_id": cid, "kind": kind, "residual_x_arcsec": rx, "residual_y_arcsec": ry,
                  "used": inl}
    return d
