"""The main job: a session of zenith frames → Φ, Λ, ξ, η with honest uncertainties.

Stages (one way): for every frame (in parallel over two threads) read the pixels, extract the
stars, query the catalogue window of paper 000's eq. 16 around the approximate zenith, compute
the stars' apparent directions in ITRS at the frame's epoch, identify.  Then, in the main
thread: refraction about the current plumb-line estimate, the plate solution of every frame,
filling of cloud-covered frames from their neighbours (paper 001), the rotation-axis point of
every opposite pair, the tilt correction, the session mean; the refraction is iterated about
the new plumb line (each pass shrinks its error by ~60"/206265").

``solve_session`` is the library call; ``dzc solve`` is a thin CLI over it.
"""
from __future__ import annotations

import csv
import dataclasses
import logging
import math
import os
import time
import contextlib
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import __version__, _scratch
from .errors import DzcError, SolveError
from .frames import OPPOSITE_TOLERANCE_DEG, FrameInfo, Session, read_frame_data, read_session
from .geometry import ARCSEC_PER_RAD, east_arc_arcsec, gnomonic, lonlat_deg, pixel_angle_rad, tangent_basis, unit_from_lonlat_deg
from .zenith import (
    axis_covariance, axis_point, check_tilt_readings, deflection_arcsec, honest_sigma, joint_adjustment,
    pair_tilt_half_sum, pair_tilt_vector, pair_variance_scale, plumb_line, session_mean, sky_axes, tilt_gain,
    within_pair_arcsec,
)

log = logging.getLogger("dzc.solve")

#: upper bound of the constant of refraction R0 (rad; ~60" at sea level and 0 °C)
REFRACTION_CONSTANT_MAX_RAD = 3.0e-4
#: minimum identified stars for a frame's plate solution
MIN_STARS = 8
#: a header (geodetic) position further than this from the solved astronomical one is wrong:
#: ξ, η are not reported (the largest deflections of the vertical on Earth are about 1')
MAX_HEADER_OFFSET_ARCSEC = 120.0
#: pairs per cycle of the papers' 16-frame scheme (the per-cycle time series of a long occupation)
CYCLE_PAIRS = 8
#: the axis pixel jumps (the camera was re-mounted or moved in its mount) when consecutive pairs'
#: axis pixels differ by more than this and 10 times their scatter: the frames are split there
AXIS_JUMP_PX = 2.0
#: ... likewise the tiltmeter's zero offset (half the sum of a pair's readings), arcsec
TILT_ZERO_JUMP_ARCSEC = 2.0


@dataclass(frozen=True)
class SolveSettings:
    """What determines the result besides the frames (hashable: used for caches and the DB)."""

    catalog: str | None = None
    plate_model: str = "affine+radial"      # docs/method.md §5: an unfitted radial distortion does not average out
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
    assume_level_arcsec: float | None = None     # no (or doubtful) tilt readings: the axis is level to this σ
    max_gap_s: float = 1800.0                     # split the frames at longer gaps (new set-up)
    max_deflection_arcsec: float = MAX_HEADER_OFFSET_ARCSEC   # |ξ| or |η| beyond: the header position is wrong
    prior_pair_sigma_arcsec: float = 0.25         # a-priori σ of one pair per axis (docs/method.md, "Uncertainty")
    instrument: str | None = None                 # instrument calibration file (docs/calibration.md)
    all_stars: bool = False                       # measure every detection, not only those the catalogue can match

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> "SolveSettings":
        """The settings of a :meth:`to_dict` (a result's ``settings``); other keys are ignored."""
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    def replace(self, **overrides) -> "SolveSettings":
        """These settings with the named fields changed (file names made strings); a name that
        is not a field raises :class:`TypeError` naming it and the valid ones."""
        unknown = sorted(set(overrides) - set(self.__dataclass_fields__))
        if unknown:
            raise TypeError(f"unknown solve setting{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                            f"(valid: {', '.join(self.__dataclass_fields__)})")
        for k in FILE_SETTINGS:
            if overrides.get(k) is not None:
                overrides[k] = str(overrides[k])
        return dataclasses.replace(self, **overrides) if overrides else self


#: the settings that name input files
FILE_SETTINGS = ("catalog", "eop_file", "dark", "flat", "bias", "bad_pixels", "instrument")


@dataclass(frozen=True)
class FrameOutcome:
    """Whether a frame (or its plate solution) can be used, and why not."""

    ok: bool = True
    reason: str = ""

    @classmethod
    def dropped(cls, reason: str) -> "FrameOutcome":
        return cls(False, reason)

    def __str__(self) -> str:   # the result's frame "status" (docs/result.md)
        return "ok" if self.ok else f"dropped: {self.reason}" if self.reason else "dropped"


FRAME_OK = FrameOutcome()


@dataclass
class FrameWork:
    """Stage-1 output for one frame (picklable; crosses process boundaries)."""

    info: FrameInfo
    stars: np.ndarray                        # dzc.extract.STAR_DTYPE
    outcome: FrameOutcome = FRAME_OK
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

    @property
    def status(self) -> str:
        """``"ok"`` or ``"dropped: why"``."""
        return str(self.outcome)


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


def earth_orientation(settings: SolveSettings):
    """The Earth-orientation tables for these settings (loaded once per process)."""
    from .eop import EarthOrientation

    key = ("eop", settings.eop_file, settings.allow_eop_extrapolation)
    if key not in _RESOURCES:
        _RESOURCES[key] = EarthOrientation(eop_file=settings.eop_file, allow_extrapolation=settings.allow_eop_extrapolation)
    return _RESOURCES[key]


def instrument_of(settings: SolveSettings):
    """The instrument calibration of these settings (:class:`dzc.instrument.Instrument`, read once
    per process and file version), or None."""
    if settings.instrument is None:
        return None
    from .instrument import load_instrument

    st = os.stat(settings.instrument) if os.path.isfile(settings.instrument) else None
    key = ("instrument", settings.instrument, st and (st.st_mtime_ns, st.st_size))
    if key not in _RESOURCES:
        _RESOURCES[key] = load_instrument(settings.instrument)
    return _RESOURCES[key]


def plate_choice(settings: SolveSettings):
    """``(plate model, camera model or None)`` of each frame's fit: the instrument's fixed camera
    model and its per-frame model when there is one, else the settings' plate model."""
    ins = instrument_of(settings)
    if ins is not None and ins.camera is not None:
        return ins.camera.plate_model, ins.camera
    return settings.plate_model, None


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
    eop = earth_orientation(settings) if eop is None else eop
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
    data, sat = _calibrated_pixels(info, settings)
    if defects:
        data = defects.apply(data, path=info.path)
    return data, sat


def _calibrated_pixels(info: FrameInfo, settings: SolveSettings):
    data = read_frame_data(info.path, info)
    sat = info.saturation_adu
    calib = _calibration(settings)
    if calib is not None:
        raw_sat = (data >= sat) if sat is not None else None
        data, bad = calib.apply(data, info.exptime_s, path=info.path,
                                out=_scratch.empty("calibrated", data.shape, np.float32))
        if raw_sat is not None:
            bad = raw_sat if bad is None else (bad | raw_sat)
            sat = None
        if bad is not None and bad.any():
            data[bad] = np.nan
    return data, sat


@dataclass(frozen=True)
class _DefectScan:
    """A frame's defect candidates from the session's defect pass (:class:`dzc.defects.FrameOutliers`)
    and the stamp (modification time, size) of the file they were read from."""

    stamp: tuple
    outliers: object


def _file_stamp(path) -> tuple:
    st = os.stat(path)
    return st.st_mtime_ns, st.st_size


def _background_after_map(scan: "_DefectScan | None", info: FrameInfo, data, defects):
    """The background grid (:func:`dzc.extract.background_cells`) of a frame's pixels after the
    defect map, from the defect pass's grid of the same pixels before it: only the cells in which
    the map changes a sampled pixel are measured again, with the grid a full measurement gives
    (~2 instead of ~19 ms for a 4096² frame).  None (the extraction measures it) without a scan,
    a map, or when the file changed since the scan."""
    if scan is None or not defects or scan.outliers is None or scan.outliers.background_raw is None:
        return None
    raw = scan.outliers.background_raw
    try:
        if tuple(scan.outliers.shape) != data.shape or _file_stamp(info.path) != scan.stamp:
            return None
    except OSError:
        return None
    from .extract import background_cells, prepare_frame

    return background_cells(prepare_frame(data), raw.cell, before=raw, changed=defects.changed_cells(raw.cell, raw.step))


#: :func:`measure_limit`: detections measured beyond the catalogue stars expected in the field
#: (stars of other catalogues, blends, the scatter of the star counts)
MEASURE_MARGIN = 200


def measure_limit(n_window: int, fov, latitude_deg: float) -> int:
    """How many detections of a frame to measure (``extract(measure_max=…)``; issue 19): the
    catalogue stars expected in the field plus :data:`MEASURE_MARGIN`.

    The expected number is the window's count (paper 000 eq. 16) times the field's share of the
    window's area (ψ0x·ψ0y over Δλ·cos φ·Δφ, about ½ for a square sensor; the whole window near the
    pole).  Identified stars are the brightest detections (the faintest has a brightness rank about
    the number identified: 161 of 3,134 detections on a realistic 4096² frame, 388 of 7,087 on one
    with a denser catalogue), so the fainter remainder only costs time: fitting them was half
    of the extraction."""
    field = fov.psi0_x_deg * fov.psi0_y_deg
    window = fov.window_lon_deg * math.cos(math.radians(latitude_deg)) * fov.window_lat_deg
    share = 1.0 if fov.window_all_longitudes or not window > 0 else min(1.0, field / window)
    return int(math.ceil(n_window * share)) + MEASURE_MARGIN


def process_frame(info: FrameInfo, settings: SolveSettings, catalog=None, eop=None, defects=None,
                  scan=None) -> FrameWork:
    """Stage 1 for one frame: pixels → stars → identified catalogue stars (no plate yet).
    ``defects``: the session's :class:`dzc.defects.DefectMap` (applied before extraction);
    ``scan``: this frame's :class:`_DefectScan` from building it, whose background grid is
    reused where the map changes no sampled pixel (the same grid, issue 19).
    Unless ``settings.all_stars``, only the detections the catalogue window can match are
    measured (:func:`measure_limit`)."""
    from .extract import extract

    t0 = time.perf_counter()
    window = catalog_window_dirs(info, settings, catalog, eop)
    limit = None if settings.all_stars else measure_limit(len(window[0]), window[2], _approx_position(info, settings)[0])
    t_cat = time.perf_counter() - t0
    t0 = time.perf_counter()
    data, sat = read_calibrated(info, settings, defects)
    t1 = time.perf_counter()
    stars, xinfo = extract(data, saturation_adu=sat, return_info=True, measure_max=limit,
                           background=_background_after_map(scan, info, data, defects))
    del data
    t2 = time.perf_counter()
    work = FrameWork(info=info, stars=stars)
    work.timing_s = {"read": t1 - t0, "extract": t2 - t1}
    work.extraction = {"saturation_adu": xinfo.saturation_adu if math.isfinite(xinfo.saturation_adu) else None,
                       "fwhm_px": xinfo.fwhm_px, "noise_adu": xinfo.noise_adu,
                       "candidates": xinfo.n_candidates, "not_measured": xinfo.n_unmeasured,
                       "masked_lines": [{"x_px": ln[0], "y_px": ln[1], "dx": ln[2], "dy": ln[3], "half_width_px": ln[4]}
                                        for ln in xinfo.lines]}
    identify_frame(work, settings, catalog, eop, window=window)
    work.timing_s["catalog"] = work.timing_s.get("catalog", 0.0) + t_cat
    if work.outcome.ok:   # the first plate here, in parallel; the main thread refines it
        t3 = time.perf_counter()
        work.plate0 = _fit(work, work.approx_zenith, settings)
        work.timing_s["plate"] = time.perf_counter() - t3
    return work


def identify_frame(work: FrameWork, settings: SolveSettings, catalog=None, eop=None, window=None) -> FrameWork:
    """Local star identification (paper 000) of a frame's extracted stars around the approximate
    zenith of ``settings`` (or the header's SITELAT/SITELONG); fills ``work`` in place.
    ``window``: the frame's :func:`catalog_window_dirs`, when the caller has it already."""
    from .catalog import sigma_pos_mas_at
    from .extract import FLAG_SUSPECT
    from .identify import identify

    info, stars = work.info, work.stars
    t2 = time.perf_counter()
    work.outcome, work.img_idx, work.cat, work.dirs = FRAME_OK, None, None, None
    good = (stars["flags"] & FLAG_SUSPECT) == 0
    if good.sum() < MIN_STARS:
        work.outcome = FrameOutcome.dropped(f"only {int(good.sum())} stars detected (clouds? need {MIN_STARS})")
        return work
    cat, dirs, fov = catalog_window_dirs(info, settings, catalog, eop) if window is None else window
    lat, lon = _approx_position(info, settings)
    zen = unit_from_lonlat_deg(lon, lat)
    work.approx_zenith = zen
    if len(cat) < MIN_STARS:
        work.outcome = FrameOutcome.dropped(f"only {len(cat)} catalogue stars in the identification window")
        return work
    t3 = time.perf_counter()
    gi = np.flatnonzero(good)
    xy = np.c_[stars["x_px"][gi], stars["y_px"][gi]]
    scale = pixel_angle_rad(info.pixel_size_x_um, info.focal_length_mm)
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
        from .identify import SCALE_TOLERANCE

        work.outcome = FrameOutcome.dropped(
            f"identification failed ({res.reason}; it assumes the header's position, SITELAT, SITELONG and DATE-OBS, "
            f"right to {max(fov.approx_max_lat_error_deg, 0.5):.2f}° and its plate scale, "
            f"{math.degrees(scale) * 3600:.3f}\"/px of FOCALLEN and XPIXSZ, to ±{SCALE_TOLERANCE:.0%})")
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
    eop = earth_orientation(settings) if eop is None else eop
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
        zen @ unit_from_lonlat_deg(*_approx_position(info, settings)[::-1]), -1.0, 1.0))))
    cat, dirs, fov = catalog_window_dirs(info, settings, catalog, eop, approx=(float(lat), float(lon)))
    if len(cat) < MIN_STARS:
        return summary, None, None, None, None
    res = identify(xy, flux, dirs, cat["mag"], center_dir=zen, scale_rad_per_px=scale_rad_per_px,
                   center_px=np.array(info.center_px), max_offset_rad=math.radians(max(fov.approx_max_lat_error_deg, 0.5)),
                   shape=info.shape)
    return summary, res, cat, dirs, zen


def run_frame(info: FrameInfo, settings: SolveSettings, catalog=None, eop=None, defects=None, scan=None) -> FrameWork:
    """:func:`process_frame`, with a frame's own problems (an unreadable file, too few stars, a
    failed identification) turned into a dropped frame; problems of the whole session (the
    catalogue, the Earth-orientation table) still raise.  The same in every execution path."""
    from .errors import CatalogError, EOPError

    try:
        return process_frame(info, settings, catalog, eop, defects, scan)
    except (CatalogError, EOPError):
        raise
    except DzcError as exc:
        return FrameWork(info=info, stars=_empty_stars(), outcome=FrameOutcome.dropped(exc.message))


def _process_frame_job(args):
    info, settings, defects, scratch, scan = args
    with _scratch_of(scratch):
        return run_frame(info, settings, defects=defects, scan=scan)


def _scratch_of(scratch):
    """``scratch.active()`` (the frame's work arrays reused from the thread's last frame:
    :mod:`dzc._scratch`), or nothing."""
    return scratch.active() if scratch is not None else contextlib.nullcontext()


def _outliers_job(args):
    """A frame's defect candidates (dzc.defects.frame_outliers) after the user's calibration, or
    None when the frame cannot be read (it is dropped later, with its reason).

    The pixels are not kept for the frame's extraction: reading the frame again from the page
    cache (~15 ms for 4096² px) costs less than holding every frame's pixels between the two
    passes, whose fresh memory (0.5 GB for 16 frames) cost ~0.3 s of page faults per solve on the
    project's machine (issue 19)."""
    from .defects import frame_outliers

    info, settings, scratch = args
    try:
        with _scratch_of(scratch):
            data, _ = _calibrated_pixels(info, settings)
            return frame_outliers(data)
    except DzcError:
        return None


class _Workers:
    """The frame workers of a solve: ``n`` threads, or a user's executor as it is.

    Threads, not processes: the extraction's and identification's kernels release the GIL (numba
    ``nogil``), and threads share what one process has loaded — the imports, the compiled
    kernels, the catalogue, the EOP table — where each worker process had to load them again
    (~1.5 s of every ``dzc solve`` on 2 cores).  Code on the workers' path that touches
    process-wide warning state holds :data:`dzc._io.WARNINGS_LOCK`.  Our threads reuse their work
    arrays from frame to frame (``scratch``, :mod:`dzc._scratch`); a user's executor does not."""

    def __init__(self, n: int = 0, executor: Executor | None = None):
        from concurrent.futures import ThreadPoolExecutor

        self.own = executor is None
        self.executor = ThreadPoolExecutor(max_workers=n, thread_name_prefix="dzc-frames") if self.own else executor
        self.scratch = _scratch.Pool() if self.own else None

    def submit(self, fn, arg):
        return self.executor.submit(fn, arg)

    def shutdown(self, cancel: bool = False) -> None:
        """Stop our own threads (a user's executor is left running); with ``cancel`` the frames
        not started are not worked on."""
        if self.own:
            self.executor.shutdown(cancel_futures=cancel)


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
    outcome: FrameOutcome


def _star_weights(work: FrameWork, scale_arcsec: float) -> np.ndarray:
    """Weights 1/σ² of the frame's matched stars in the plate fit (:func:`dzc.plate.star_sigma_arcsec`)."""
    from .plate import star_sigma_arcsec

    return 1.0 / star_sigma_arcsec(work.stars[work.img_idx], scale_arcsec, work.sigma_cat_arcsec) ** 2


def _refracted(dirs: np.ndarray, zenith: np.ndarray, info: FrameInfo) -> np.ndarray:
    from .apparent import refract

    atm, _ = _atmosphere(info)
    return refract(dirs, zenith, atm)


def _fit(work: FrameWork, zenith: np.ndarray, settings: SolveSettings, extra=None) -> FramePlate:
    from .plate import fit_plate

    plate_model, camera = plate_choice(settings)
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
        return FramePlate(None, xy, dirs, w, ids, filled, FrameOutcome.dropped(f"only {len(xy)} identified stars"))
    try:
        kw = {} if camera is None else {"camera": camera}
        plate = fit_plate(xy, dirs, weights=w, model=plate_model, center_px=np.array(info.center_px),
                          shape=info.shape, tangent=zenith, **kw)
    except DzcError as exc:
        return FramePlate(None, xy, dirs, w, ids, filled, FrameOutcome.dropped(f"plate solution failed ({exc.message})"))
    return FramePlate(plate, xy, dirs, w, ids, filled, FRAME_OK)


@dataclass
class PairSolution:
    """One opposite pair: the values of its row in the result's ``pairs`` (docs/result.md), in
    that order, and (not written) what the session's σ, tilt check and set-up split use."""

    frames: list
    astronomical_latitude_deg: float
    astronomical_longitude_deg: float
    axis_x_px: float
    axis_y_px: float
    axis_mismatch_arcsec: float
    tilt_correction_lat_arcsec: float
    tilt_correction_lon_arcsec: float
    tilt_available: bool                     # tilt-corrected (both frames have readings, and they are used)
    formal_sigma_latitude_arcsec: float
    formal_sigma_longitude_arcsec: float
    stars_used: list
    rms_arcsec: list
    epoch_utc: str
    used: bool | None = None                 # in the session mean (None: not decided yet)
    weight_latitude: float | None = None     # its weight in the mean, 1/g_k (dzc.zenith.pair_variance_scale; 1: a typical pair)
    weight_longitude: float | None = None
    ij: tuple = field(default=(), repr=False)                          # the frames' indices in the part
    axis_dir: np.ndarray | None = field(default=None, repr=False)      # the axis point's direction
    axis_pixel: np.ndarray | None = field(default=None, repr=False)
    jac: np.ndarray | None = field(default=None, repr=False)           # M = (J_i − J_j) / 2 at the axis pixel
    tilt: np.ndarray | None = field(default=None, repr=False)          # the measured tilt vector (None: no readings)
    tilt_half_sum: np.ndarray | None = field(default=None, repr=False)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in _PAIR_KEYS}


_PAIR_KEYS = tuple(f.name for f in dataclasses.fields(PairSolution))[:17]


def _pair_solution(fi: FrameWork, fj: FrameWork, pi: FramePlate, pj: FramePlate, ij=(), use_tilt: bool = True) -> PairSolution:
    """One opposite pair: its axis point, tilt correction and plumb line."""
    ap = axis_point(pi.plate.pixel_to_dir, pj.plate.pixel_to_dir, fi.info.center_px)
    _, e, n = tangent_basis(ap.direction)
    B = np.stack([e, n])
    ci = B @ pi.plate.pixel_to_dir_cov(ap.pixel[None])[0] @ B.T
    cj = B @ pj.plate.pixel_to_dir_cov(ap.pixel[None])[0] @ B.T
    cov = axis_covariance(ap, ci, cj)
    tilt = np.zeros(3)
    meas = half_sum = None
    tilt_ok = fi.info.has_tilt and fj.info.has_tilt and use_tilt
    if fi.info.has_tilt and fj.info.has_tilt:
        ex, ey = sky_axes(pi.plate.pixel_to_dir, ap.pixel)
        ti = (fi.info.tilt_x_arcsec, fi.info.tilt_y_arcsec)
        tj = (fj.info.tilt_x_arcsec, fj.info.tilt_y_arcsec)
        meas = pair_tilt_vector(ti, tj, ex, ey)
        half_sum = pair_tilt_half_sum(ti, tj, ex, ey)
        if tilt_ok:
            tilt = meas
    lon, lat = lonlat_deg(plumb_line(ap.direction, tilt))
    dt = -tilt * ARCSEC_PER_RAD
    return PairSolution(
        frames=[fi.info.name, fj.info.name], astronomical_latitude_deg=lat, astronomical_longitude_deg=lon,
        axis_x_px=float(ap.pixel[0]), axis_y_px=float(ap.pixel[1]), axis_mismatch_arcsec=ap.mismatch_arcsec,
        tilt_correction_lat_arcsec=float(dt @ n), tilt_correction_lon_arcsec=float(dt @ e), tilt_available=bool(tilt_ok),
        formal_sigma_latitude_arcsec=float(math.sqrt(cov[1, 1]) * ARCSEC_PER_RAD),
        formal_sigma_longitude_arcsec=float(math.sqrt(cov[0, 0]) * ARCSEC_PER_RAD),
        stars_used=[pi.plate.n_inliers, pj.plate.n_inliers], rms_arcsec=[pi.plate.rms_arcsec, pj.plate.rms_arcsec],
        epoch_utc=(fi.info.t_mid + 0.5 * (fj.info.t_mid - fi.info.t_mid)).isot,
        ij=tuple(ij), axis_dir=ap.direction, axis_pixel=ap.pixel, jac=0.5 * (ap.jac_i - ap.jac_j),
        tilt=meas, tilt_half_sum=half_sum)


# --------------------------------------------------------------------------- the result

@dataclass
class SessionResult:
    data: dict
    works: list = field(default_factory=list, repr=False)
    plates: list = field(default_factory=list, repr=False)
    defect_map: object = field(default=None, repr=False)     # the dzc.defects.DefectMap used (or None)
    pairs: list = field(default_factory=list, repr=False)    # the PairSolution of every pair solved

    def to_dict(self) -> dict:
        return self.data

    @property
    def latitude_deg(self) -> float:
        return self.data["astronomical_latitude_deg"]

    @property
    def longitude_deg(self) -> float:
        return self.data["astronomical_longitude_deg"]


def write_result_json(result: SessionResult | dict, path) -> Path:
    """Write the result JSON (docs/result.md) atomically (strict JSON: NaN → null)."""
    from ._io import write_json_atomic

    return write_json_atomic(path, result.to_dict() if isinstance(result, SessionResult) else result)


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
            cache: dict | None, progress: Callable | None, defect_map=None,
            meanwhile: Callable | None = None) -> tuple[list[FrameWork], object]:
    """The per-frame work: (phase A) every frame's defect candidates and the session's defect
    map, (phase B) extraction and identification of every frame with that map applied.
    ``meanwhile()`` is called in this thread while the workers do phase A (before phase B when
    there is no phase A); phase B's workers rely on what it loads.  Returns ``(works, defect_map)``."""
    n = len(session.frames)
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    pool = None
    if executor is not None:
        pool = _Workers(executor=executor)
    elif workers > 1 and n >= 3:
        pool = _Workers(workers)
    ok = False
    scans: list = [None] * n   # (each frame's defect-pass scan, for its extraction)
    with _scratch.Pool().active():   # (the frames worked on in this thread reuse its work arrays)
        try:
            if defect_map is not None:
                defects = defect_map
                if meanwhile is not None:
                    meanwhile()
            else:
                defects = _session_defects(session, settings, pool, cache, meanwhile, scans)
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
            if pool is not None and len(todo) > 1:
                futs = {pool.submit(_process_frame_job, (session.frames[k], settings, defects, pool.scratch, scans[k])): k
                        for k in todo}
                from concurrent.futures import as_completed

                for fut in as_completed(futs):
                    k = futs[fut]
                    out[k] = fut.result()
                    done += 1
                    if progress:
                        progress(done, n, session.frames[k].name)
            else:
                cat = _catalog(settings)
                eop = earth_orientation(settings)
                for k in todo:
                    out[k] = run_frame(session.frames[k], settings, cat, eop, defects, scans[k])
                    done += 1
                    if progress:
                        progress(done, n, session.frames[k].name)
            ok = True
        finally:
            if pool is not None:
                pool.shutdown(cancel=not ok)   # (a refusal: the frames not started are not worked on)
    if cache is not None:
        for k in todo:
            cache[_cache_key(session.frames[k], settings) + (dkey,)] = out[k]
    return out, defects  # type: ignore[return-value]


def prepare_frames(frames, settings: SolveSettings | None = None, *, cache: dict, defect_map=None):
    """The per-frame work of ``frames`` (paths or :class:`~dzc.frames.FrameInfo`; pixels →
    stars → identified stars → first plate), done now and kept in ``cache`` for a later
    :func:`solve_sessions` with the same ``cache``, settings and ``defect_map`` (``dzc watch``
    does this as each frame arrives, so the solution after a new pair has only the last frame
    to measure).  In this process, one frame after the other.

    Returns the defect map used, to pass to the later solve (None with ``defects="off"``).  When
    the settings' defect mode builds the map from the whole session (``auto``, ``session``) and
    no ``defect_map`` is given, nothing is done (the map is not known yet) and None returned."""
    from .frames import read_frame_info

    settings = settings if settings is not None else SolveSettings()
    infos = [f if isinstance(f, FrameInfo) else read_frame_info(f) for f in frames]
    if not infos:
        return defect_map
    if defect_map is None:
        if settings.defects not in ("cache", "off"):
            return None
        defect_map = _session_defects(Session(frames=infos, pairs=[]), settings, None, None)   # not the frames' pixels
    session = _with_instrument(Session(frames=infos, pairs=[]), settings)
    _session_resources(session, settings)
    _stage1(session, settings, executor=None, workers=1, cache=cache, progress=None, defect_map=defect_map)
    return defect_map


def learn_defects(frames, settings: SolveSettings | None = None):
    """Build the defect map of these frames (FrameInfo list of one sensor) and keep it as their
    instrument's map for later sessions; returns it, or None when there are too few frames."""
    from . import defects as D

    settings = settings or SolveSettings()
    with _scratch.Pool().active():
        outs = [_outliers_job((f, settings, None)) for f in frames]
    outs = [o for o in outs if o is not None and o.shape == frames[0].shape]
    if len(outs) < D.MIN_FRAMES:
        return None
    dm = D.build_defect_map(outs, instrument=D.instrument_key(frames[0]))
    dm.save_cache()
    return dm


def _session_defects(session: Session, settings: SolveSettings, pool: "_Workers | None", cache: dict | None,
                     meanwhile: Callable | None = None, scans: list | None = None):
    """The defect map used for this session (docs/extract.md, "Defect map"), or None;
    ``meanwhile()`` is called (once) while the workers scan the frames, or first; ``scans[k]``
    is set to frame k's :class:`_DefectScan` when the map is built from the session.

    ``auto``: built from the session's own frames when it has at least
    :data:`dzc.defects.MIN_FRAMES` (and kept as the instrument's map), else the instrument's
    cached map; ``session``: from the session only; ``cache``: the cached map only; ``off``:
    none.  A user's bad-pixel mask (``--bad-pixels``) is applied in any case (by the calibration).
    """
    pending = [meanwhile] if meanwhile is not None else []

    def run_meanwhile():
        while pending:
            pending.pop()()

    dm = _defect_map_of(session, settings, pool, cache, run_meanwhile, scans)
    run_meanwhile()
    return dm


def _defect_map_of(session: Session, settings: SolveSettings, pool: "_Workers | None", cache: dict | None,
                   meanwhile: Callable, scans: list | None):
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
        stamps: list = [None] * len(frames)
        todo = []
        for k, info in enumerate(frames):
            stamps[k] = _file_stamp(info.path)   # (before it is read: a later change shows as another stamp)
            key = ("outliers",) + _cache_key(info, settings)
            if cache is not None and key in cache:
                outs[k] = cache[key]
            else:
                todo.append(k)
        if pool is not None and len(todo) > 1:
            from . import extract   # noqa: F401  (its kernels loaded here, not by two workers at once)

            futs = [pool.submit(_outliers_job, (frames[k], settings, pool.scratch)) for k in todo]
            meanwhile()
            got = [f.result() for f in futs]
        else:
            got = [_outliers_job((frames[k], settings, None)) for k in todo]
        for k, o in zip(todo, got):
            outs[k] = o
            if cache is not None and o is not None:
                cache[("outliers",) + _cache_key(frames[k], settings)] = o
        if scans is not None:
            for k, o in enumerate(outs):
                scans[k] = _DefectScan(stamps[k], o) if o is not None else None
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


def _cache_key(info: FrameInfo, settings: SolveSettings):
    st = info.path.stat()
    return (str(info.path.resolve()), st.st_mtime_ns, st.st_size, settings.catalog, settings.approx_lat_deg,
            settings.approx_lon_deg, settings.eop_file, settings.allow_eop_extrapolation, settings.plate_model,
            settings.dark, settings.flat, settings.bias, settings.bad_pixels, settings.defects, settings.blind)


class _Stage2Memo:
    """Stage 2's plates, pairs and filling decisions of earlier solves with the same ``cache``
    (``dzc watch`` solves again after each new pair), reused where their inputs are the same.

    A plate is reused when it was fitted to the same frame's work (the same cached
    :class:`FrameWork` object) with the same filled stars and settings, about a vertical that
    differs from the one asked for by less than the refraction iteration's own tolerance (the
    stars then differ by R0·δ < 0.1 mas: :func:`_plates_and_pairs`).  A pair's solution is reused
    when both its plates are; a frame's filling when it and its neighbours are the same objects.
    Each entry keeps the objects it was made of, so an identity test cannot be fooled by a
    recycled ``id``.  Without a ``cache`` there is no memo and every solve starts afresh."""

    def __init__(self):
        self.plates: dict[int, list] = {}
        self.pairs: dict[tuple, tuple] = {}
        self.fills: dict[int, tuple] = {}

    def fit(self, work: FrameWork, zenith: np.ndarray, settings: SolveSettings, extra=None) -> FramePlate:
        kept = self.plates.setdefault(id(work), [])
        for hit in kept:
            if (hit[0] is work and hit[1] is extra and hit[2] == settings
                    and _moved_arcsec(hit[3], zenith) * REFRACTION_CONSTANT_MAX_RAD < 1e-4):
                return hit[4]
        fp = _fit(work, zenith, settings, extra)
        kept[:] = [h for h in kept[-1:] if h[0] is work] + [(work, extra, settings, zenith, fp)]   # the last two
        return fp

    def pair(self, fi: FrameWork, fj: FrameWork, pi: FramePlate, pj: FramePlate, ij, use_tilt: bool) -> PairSolution:
        key = (id(pi), id(pj), use_tilt)
        hit = self.pairs.get(key)
        if hit is not None and hit[0] is pi and hit[1] is pj and hit[2] is fi and hit[3] is fj:
            return dataclasses.replace(hit[4], ij=tuple(ij), used=None, weight_latitude=None, weight_longitude=None)
        sol = _pair_solution(fi, fj, pi, pj, ij, use_tilt)
        if len(self.pairs) > 4096:   # a long occupation: keep the memo small
            self.pairs.clear()
        self.pairs[key] = (pi, pj, fi, fj, sol)
        return dataclasses.replace(sol)


def _moved_arcsec(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two unit vectors (arcsec)."""
    return float(np.linalg.norm(np.cross(a, b))) * ARCSEC_PER_RAD


def _memo_of(cache: dict | None) -> _Stage2Memo | None:
    if cache is None:
        return None
    memo = cache.get(("stage2-memo",))
    if memo is None:
        memo = cache[("stage2-memo",)] = _Stage2Memo()
    return memo


def _fill_extras(works: list[FrameWork], plates: list[FramePlate | None], session: Session, warnings: list[str],
                 method: str = "rigorous", eop=None, memo: "_Stage2Memo | None" = None) -> dict[int, dict]:
    """Paper 001: for frames that need it, predict their missing stars from the two neighbours
    (the frames before and after in time), through the paper's 4-parameter trajectory or the
    rigorous predictor (the neighbours' plates, encoder turn and Earth rotation).  ``memo``: the
    decisions of an earlier solve, reused for frames whose inputs are the same objects."""
    extras: dict[int, dict] = {}
    ok = [k for k, p in enumerate(plates) if p is not None and p.plate is not None]

    def frame_dict(j):
        obs = ~plates[j].filled
        return {"ids": plates[j].ids[obs], "xy": plates[j].xy[obs], "plate": plates[j].plate,
                "rotation_deg": works[j].info.rotation_deg, "t_mid": works[j].info.t_mid}

    for k in ok:
        w = works[k]
        nbrs = [j for j in (k - 1, k + 1) if j in ok]
        if not nbrs:
            continue
        made_of = (w, plates[k], method, eop) + tuple(x for j in nbrs for x in (works[j], plates[j]))
        hit = memo.fills.get(id(w)) if memo is not None else None
        if hit is not None and len(hit[0]) == len(made_of) and all(a is b for a, b in zip(hit[0], made_of)):
            extra, notes = hit[1]
        else:
            extra, notes = _fill_one(k, nbrs, works, plates, frame_dict, method, eop)
            if memo is not None:
                memo.fills[id(w)] = (made_of, (extra, notes))
        warnings += notes
        if extra is not None:
            extras[k] = extra
    return extras


def _fill_one(k: int, nbrs: list[int], works, plates, frame_dict, method: str, eop):
    """Frame ``k``'s filled stars from its neighbours ``nbrs`` (:func:`_fill_extras`): ``(extra or
    None, warning lines)``."""
    from . import fill as fillmod
    from .apparent import ApparentPlaces, Site

    w = works[k]
    tgt = frame_dict(k)
    tgt.pop("plate")
    nb = [frame_dict(j) for j in nbrs]
    size = (w.info.naxis1, w.info.naxis2)
    need, reason, _ = fillmod.needs_filling(tgt["ids"], tgt["xy"], nb, size)
    if not need:
        return None, []
    use = method if (method == "paper" or len(nbrs) == 2) else "paper"
    try:
        fr = fillmod.fill_frame(tgt, nb, size=size, center=w.info.center_px, method=use)
    except DzcError as exc:
        return None, [f"{w.info.name}: {reason}; filling failed ({exc.message})"]
    new = np.asarray(fr.filled, bool)
    if not new.any():
        return None, []
    ids, xy, sig_px = np.asarray(fr.ids)[new], np.asarray(fr.xy)[new], np.asarray(fr.sigma_px, float)[new]
    # the filled stars' catalogue rows, and their directions at this frame's epoch
    rows = {}
    for j in nbrs:
        for r in works[j].cat:
            rows[int(r["catalog_id"])] = r
    keep = [i for i, cid in enumerate(ids) if int(cid) in rows]
    if not keep:
        return None, []
    ids, xy, sig_px = ids[keep], xy[keep], sig_px[keep]
    cat = np.array([rows[int(c)] for c in ids], dtype=works[nbrs[0]].cat.dtype)
    info = w.info
    site = Site(info.site_lat_deg, info.site_lon_deg, info.site_height_m) if w.approx_site_deg is None else \
        Site(w.approx_site_deg[0], w.approx_site_deg[1], info.site_height_m)
    dirs = ApparentPlaces(info.t_mid, site, eop=eop).directions_itrs(cat)
    sig_arcsec = np.hypot(np.where(np.isfinite(sig_px), sig_px, 0.3), 0.05) * info.pixel_scale_x_arcsec
    extra = {"xy": xy, "dirs": dirs, "ids": ids.astype(np.int64), "weights": 1.0 / sig_arcsec ** 2}
    return extra, [f"{info.name}: {reason}; filled {len(ids)} stars from {' and '.join(works[j].info.name for j in nbrs)} ({use} predictor)"]


def _check_settings(settings: SolveSettings) -> None:
    from .plate import MODELS

    if settings.fill_method not in ("paper", "rigorous"):
        raise SolveError(f"unknown filling method {settings.fill_method!r} (choose paper or rigorous)")
    if settings.plate_model not in MODELS:
        raise SolveError(f"unknown plate model {settings.plate_model!r} (choose from {', '.join(MODELS)})")
    a = settings.assume_level_arcsec
    if a is not None and not (math.isfinite(a) and 0 < a <= 600):
        raise SolveError(f"--assume-level must be a σ in (0, 600] arcsec, not {a:g}")
    if not (settings.max_gap_s > 0):
        raise SolveError(f"--max-gap must be positive, not {settings.max_gap_s:g} s")
    if not (settings.max_deflection_arcsec > 0):
        raise SolveError(f"--max-deflection must be positive, not {settings.max_deflection_arcsec:g}\"")
    if not (settings.prior_pair_sigma_arcsec > 0):
        raise SolveError(f"the a-priori pair σ must be positive, not {settings.prior_pair_sigma_arcsec:g}\"")


_SOLVE_DOC = """
    ``settings``: a :class:`SolveSettings` (default: its defaults); further keyword arguments
    are :class:`SolveSettings` fields that replace those of ``settings`` (``plate_model=``,
    ``eop_file=``, ``assume_level_arcsec=``, …; another name raises :class:`TypeError`).
    ``cache`` (a dict kept by the caller, e.g. ``dzc watch``) keeps the per-frame work between
    calls, and stage 2's plates, pairs and filling where their inputs are unchanged (a plate
    fitted about a plumb line within 0.1 mas of star shift of the new one: the result equals a
    solve without the cache to that); ``executor`` runs the per-frame work (default: ``workers`` threads, 2 or the cores; a
    ``concurrent.futures`` executor of processes works too).
    ``defect_map``: a :class:`dzc.defects.DefectMap` to use as it is (``dzc watch`` keeps the one
    of its first solution), instead of the settings' ``defects`` mode (``auto``: from the
    session's frames, else the instrument's cached one; ``session``, ``cache``, ``off``).
    ``dark``, ``flat``, ``bias``, ``bad_pixels``: the user's calibration files (docs/calib.md).
    ``assume_level_arcsec``: solve frames without (trustworthy) TILTX/TILTY, the axis' unknown
    tilt counted in σ with this standard uncertainty per axis (otherwise such frames are refused);
    ``max_gap_s``: frames further apart belong to different set-ups (sessions);
    ``max_deflection_arcsec``: |ξ| or |η| beyond it means a wrong header position (ξ, η null).
"""


def solve_sessions(source, settings: SolveSettings | None = None, *, progress: Callable | None = None,
                   cache: dict | None = None, executor: Executor | None = None, workers: int | None = None,
                   defect_map=None, **overrides) -> list[SessionResult]:
    """Solve the frames of a folder (or a list of files) that may be of several set-ups.

    The frames are split where they are more than ``max_gap_s`` apart, where the header site moves
    (:func:`dzc.frames.split_frames`) or where the rotation axis' pixel jumps; pairs never join two
    parts.  Returns one :class:`SessionResult` per part that could be solved, in time order (each
    says which part it is in ``result["part"]``); raises :class:`~dzc.errors.SolveError` when no
    part can be solved.
    """
    t_start = time.perf_counter()
    settings = (settings if settings is not None else SolveSettings()).replace(**overrides)
    _check_settings(settings)
    full = _with_instrument(read_session(source, require_pairs=True, split=True), settings)
    _check_calibration(full, settings)
    res: list = []

    def meanwhile():   # (in this thread while the workers scan the frames for defects)
        res.extend(_session_resources(full, settings))
        _import_later_modules()

    works_all, dmap = _stage1(full, settings, executor=executor, workers=workers, cache=cache, progress=progress,
                              defect_map=defect_map, meanwhile=meanwhile)
    cat, eop = res
    clock = (t_start, time.perf_counter())
    done, strays = _solve_parts(source, full, works_all, settings, dmap, cat, eop, clock, _memo_of(cache))
    return _part_results(source, full, done, strays)


def solve_session(source, settings: SolveSettings | None = None, **kwargs) -> SessionResult:
    """Solve a session (a folder of frames, or a list of files) for the plumb line; the keyword
    arguments are those of :func:`solve_sessions`.

    Returns a :class:`SessionResult` whose ``to_dict()`` is the JSON of docs/result.md.  Raises a
    :class:`~dzc.errors.DzcError` (one line: file and cause) when no position can be determined,
    and when the frames are of more than one set-up (:func:`solve_sessions` solves each).
    """
    results = solve_sessions(source, settings, **kwargs)
    part = results[0].data["part"]
    if part["of"] > 1:
        why = next((r.data["part"]["begins"] for r in results if r.data["part"]["begins"]), None)
        raise SolveError(f"the frames form {part['of']} sessions ({why}): one answer would mix set-ups; solve them "
                         "separately ('dzc solve' does, and solve_sessions() in Python) or raise --max-gap",
                         Path(source) if isinstance(source, (str, os.PathLike)) else None)
    return results[0]


solve_sessions.__doc__ += _SOLVE_DOC
solve_session.__doc__ += _SOLVE_DOC


def _with_instrument(full: Session, settings: SolveSettings) -> Session:
    """The session's frames with the instrument's tiltmeter and encoder calibration applied
    (docs/calibration.md); refused in one line when it is for another sensor."""
    ins = instrument_of(settings)
    if ins is None:
        return full
    from .instrument import check_frames_fit

    check_frames_fit(ins, full.frames[0].shape, ins.path)
    return dataclasses.replace(full, frames=[ins.apply_to_frame(f) for f in full.frames])


def _check_calibration(full: Session, settings: SolveSettings) -> None:
    """Load the user's calibration frames (before any worker needs them) and refuse, in one line, a
    calibration of another size than the frames."""
    calib = _calibration(settings)
    if calib is not None and calib.shape is not None and tuple(calib.shape) != full.frames[0].shape:
        name = next(iter(calib.paths.values()), None)
        raise SolveError(f"calibration is {calib.shape[1]} x {calib.shape[0]} px but the frames are "
                         f"{full.frames[0].naxis1} x {full.frames[0].naxis2} px", name)


#: the modules the frames' extraction and identification and stage 2 import on first use, in
#: every solve: :func:`_stage1` imports them in the calling thread while the workers scan the
#: frames for defects (issue 19: imported in a worker, they held up both workers at the first
#: frame's extraction, ~0.4 s of every ``dzc solve``)
LATER_MODULES = ("scipy.spatial", "scipy.special", "scipy.sparse.csgraph",
                 "scipy.spatial.transform", "dzc.apparent", "dzc.fov", "dzc.identify", "dzc.fill", "dzc.geoid",
                 "dzc.timeseries")


def _import_later_modules() -> None:
    import importlib

    for name in LATER_MODULES:
        importlib.import_module(name)


def _session_resources(full: Session, settings: SolveSettings):
    """The catalogue and the Earth-orientation tables, after refusing (one clear line each) a
    calibration of another size than the frames and epochs beyond the EOP table."""
    _check_calibration(full, settings)
    cat = _catalog(settings)
    eop = earth_orientation(settings)
    eop.at(full.frames[0].t_mid)
    eop.at(full.frames[-1].t_mid)
    return cat, eop


@dataclass
class _Part:
    """One set-up's frames on their way through stage 2 (:func:`_solve_part`)."""

    source: object
    session: Session
    works: list
    settings: SolveSettings
    defects: object
    cat: object
    eop: object
    warnings: list = field(default_factory=list)
    memo: "_Stage2Memo | None" = None   # stage 2 of earlier solves with the same cache (dzc watch)


def _solve_parts(source, full: Session, works_all, settings, dmap, cat, eop, clock, memo=None):
    """Solve every set-up of the frames, split further where the axis pixel or the tilt zero
    jumps.  Returns ``(done, strays)``: ``done`` the ``(session, why it begins, SessionResult or
    SolveError)`` in time order, ``strays`` the warnings about frames without a pair."""
    from .frames import sessions_of

    index = {id(f): k for k, f in enumerate(full.frames)}
    todo = list(sessions_of(full, max_gap_s=settings.max_gap_s))
    done: list[tuple[Session, str | None, SessionResult | DzcError]] = []
    strays: list[str] = []
    while todo:
        sess, why = todo.pop(0)
        if not sess.pairs:   # stray frames (a test exposure after a gap): not a session of their own
            strays.append(f"{len(sess.frames)} frame(s) from {sess.frames[0].name} not used: no opposite pair among "
                          f"them{' (after ' + why + ')' if why else ''}")
            continue
        part = _Part(source, sess, [works_all[index[id(f)]] for f in sess.frames], settings, dmap, cat, eop,
                     list(sess.warnings), memo)
        try:
            res, jump = _solve_part(part, clock)
        except SolveError as exc:
            done.append((sess, why, exc))
            continue
        if jump is not None:
            first, reason = jump
            a = [f for f in sess.frames if f.t_mid < first.t_mid]
            b = [f for f in sess.frames if f.t_mid >= first.t_mid]
            todo[:0] = [(_sub_session(sess, a), why), (_sub_session(sess, b), reason)]
            continue
        done.append((sess, why, res))
    done.sort(key=lambda d: d[0].frames[0].t_mid.jd)
    return done, strays


def _part_results(source, full: Session, done, strays) -> list[SessionResult]:
    """The solved parts, each told which part it is and what became of the others."""
    results = [d[2] for d in done if isinstance(d[2], SessionResult)]
    if not done:
        raise SolveError("no opposite pair: no two frames of one set-up whose ROTATANG differ by 180 deg (+-2)",
                         Path(source) if isinstance(source, (str, os.PathLike)) else full.frames[0].path)
    for r in results:
        r.data["warnings"][:0] = strays
    if not results:
        raise done[0][2] if len(done) == 1 else SolveError(
            f"none of the {len(done)} sessions in these frames could be solved; the first: {done[0][2].message}",
            done[0][2].path)
    n = len(done)
    for k, (sess, why, res) in enumerate(done):
        if not isinstance(res, SessionResult):
            continue
        res.data["part"] = {"index": k + 1, "of": n, "first_frame": sess.frames[0].name, "last_frame": sess.frames[-1].name,
                            "frames": len(sess.frames), "begins": why}
        if n > 1:
            others = [f"{d[0].frames[0].name}…{d[0].frames[-1].name}: " + (
                "solved separately" if isinstance(d[2], SessionResult) else f"not solved ({d[2].message})")
                for j, d in enumerate(done) if j != k]
            res.data["warnings"].insert(0, f"the frames form {n} sessions; this is part {k + 1} ({sess.frames[0].name}"
                                        f"…{sess.frames[-1].name}{', after ' + why if why else ''}); " + "; ".join(others))
    return results


def _sub_session(sess: Session, frames: list) -> Session:
    from .frames import pair_frames

    return Session(frames=frames, pairs=pair_frames(frames), warnings=list(sess.warnings))


# --------------------------------------------------------------------------- stage 2 of one part

def _solve_part(part: _Part, clock: tuple[float, float]):
    """Stage 2 and the result of one set-up's frames.  Returns ``(SessionResult, None)`` or
    ``(None, (first frame of a new part, why))`` when the axis pixel or the tilt zero jumps."""
    part.session = _pairs_by_plates(part)
    _unpaired(part.works, part.session, part.warnings)
    part.session = _pairs_with_tilt(part)
    works, settings = part.works, part.settings
    t_sol = time.perf_counter()
    plates, pairs, mean = _plates_and_pairs(works, part.session, settings, part.warnings, part.eop, memo=part.memo)
    if not pairs:
        raise _no_pair_error(works, plates, part.session)
    jump = _axis_jump(pairs, works)
    if jump is not None:
        return None, jump
    check = _tilt_check([p for p, u in zip(pairs, mean.used) if u], works)   # (not the robust mean's outliers)
    if not check.ok:
        if settings.assume_level_arcsec is None:
            raise SolveError(f"{check.reason}: not used; give --assume-level ARCSEC to solve without the readings "
                             "(the axis' tilt counted in σ)", part.session.frames[0].path.parent)
        part.warnings.append(f"tilt readings not used: {check.reason}")
        plates, pairs, mean = _plates_and_pairs(works, part.session, settings, [], part.eop, use_tilt=False,
                                                memo=part.memo)
    assert mean is not None
    for p, u, w in zip(pairs, mean.used, _pair_weights(pairs, settings)):
        p.used = bool(u)
        p.weight_latitude, p.weight_longitude = float(w[0]), float(w[1])
    timing = (*clock, t_sol, time.perf_counter())
    return _session_result(part, plates, pairs, mean, check, timing), None


def _pairs_with_tilt(part: _Part) -> Session:
    """The part's session, without the pairs of frames lacking TILTX/TILTY unless a level is
    assumed (``--assume-level``); refused when no pair is left."""
    session, works, assume = part.session, part.works, part.settings.assume_level_arcsec
    has = [w.info.has_tilt for w in works]
    paired = sorted({k for ij in session.pairs for k in ij})
    no_tilt = [works[k].info.name for k in paired if not has[k]]
    if not no_tilt or assume is not None:
        return session
    if len(no_tilt) == len(paired):
        raise SolveError("no TILTX/TILTY in the frames: the plumb line is then uncertain by the instrument's "
                         "unknown tilt; give --assume-level ARCSEC (the axis' level, σ per axis) to solve with it "
                         "counted in σ", session.frames[0].path.parent)
    part.warnings.append(f"no TILTX/TILTY in {len(no_tilt)} frame(s) ({', '.join(no_tilt[:3])}{'…' if len(no_tilt) > 3 else ''}): "
                         "their pairs are not used (--assume-level ARCSEC uses them, the tilt counted in σ)")
    session = Session(frames=session.frames, pairs=[(i, j) for i, j in session.pairs if has[i] and has[j]],
                      warnings=session.warnings)
    if not session.pairs:
        raise SolveError("no opposite pair with TILTX/TILTY in both frames; give --assume-level ARCSEC to solve "
                         "without them", session.frames[0].path.parent)
    return session


def _plates_and_pairs(works: list[FrameWork], session: Session, settings: SolveSettings, warnings: list[str], eop,
                      use_tilt: bool = True, memo: _Stage2Memo | None = None):
    """Stage 2: plate solutions (refraction iterated about the plumb line), filling, the pairs and
    their robust mean.  ``use_tilt``: whether the pairs are tilt-corrected (where both frames have readings).
    ``memo``: plates, pairs and filling of earlier solves, reused where their inputs are the same
    (:class:`_Stage2Memo`: a plate fitted about a vertical within the iteration's tolerance).
    Returns ``(plates, pairs, mean)``; ``pairs`` empty (and ``mean`` None) when no pair could be solved."""
    fit = memo.fit if memo is not None else _fit
    zenith = _start_zenith(works, session, settings)
    plates: list[FramePlate | None] = [None] * len(works)
    pairs: list[PairSolution] = []
    extras: dict[int, dict] = {}
    mean = None
    fill_notes: list[str] = []
    for it in range(max(1, settings.refraction_iterations) + 1):
        if it == 0:   # refraction about each frame's approximate zenith: the workers' first plates
            plates = [(w.plate0 if w.plate0 is not None else fit(w, w.approx_zenith, settings))
                      if w.outcome.ok else None for w in works]
        else:
            plates = [(fit(w, zenith, settings, extras.get(k)) if w.outcome.ok else None)
                      for k, w in enumerate(works)]
        if it == 0 and settings.fill:
            extras = _fill_extras(works, plates, session, fill_notes, settings.fill_method, eop, memo)
            for k in extras:   # refit the filled frames only
                plates[k] = fit(works[k], works[k].approx_zenith, settings, extras[k])
        pairs = _solve_pairs(works, plates, session, use_tilt, memo)
        if not pairs:
            break
        mean = _pairs_mean(pairs, settings)
        new_zenith = unit_from_lonlat_deg(mean.lon_deg, mean.lat_deg)
        moved = np.linalg.norm(np.cross(new_zenith, zenith)) * ARCSEC_PER_RAD
        zenith = new_zenith
        # refraction (≤ R0·tan z, R0 < 3e-4 rad) about a vertical off by `moved` shifts the stars by
        # about R0·moved: iterate until that is below 0.1 mas
        if moved * REFRACTION_CONSTANT_MAX_RAD < 1e-4:
            break
    warnings += fill_notes
    return plates, pairs, mean


def _start_zenith(works: list[FrameWork], session: Session, settings: SolveSettings) -> np.ndarray:
    """The first vertical of the refraction: the mean of the frames' approximate zeniths."""
    zs = [w.approx_zenith for w in works if w.outcome.ok and w.approx_zenith is not None]
    if zs:
        return unit_mean(zs)
    lat0, lon0 = _approx_position(session.frames[0], settings)
    return unit_from_lonlat_deg(lon0, lat0)


def _solve_pairs(works, plates, session: Session, use_tilt: bool, memo: _Stage2Memo | None = None) -> list[PairSolution]:
    """The opposite pairs whose two frames have a plate solution."""
    solve = memo.pair if memo is not None else _pair_solution
    out = []
    for i, j in session.pairs:
        pi, pj = plates[i], plates[j]
        if pi is None or pj is None or pi.plate is None or pj.plate is None:
            continue
        out.append(solve(works[i], works[j], pi, pj, (i, j), use_tilt))
    return out


def _pair_weights(pairs: list[PairSolution], settings: SolveSettings) -> np.ndarray:
    """Each pair's weight per axis (latitude, longitude) in the session mean: the inverse of its
    expected variance relative to the typical pair's, 1/g_k (dzc.zenith.pair_variance_scale), the
    same weights dzc.zenith.honest_sigma assumes."""
    formal = np.array([[p.formal_sigma_latitude_arcsec, p.formal_sigma_longitude_arcsec] for p in pairs])
    return 1.0 / pair_variance_scale(formal, settings.prior_pair_sigma_arcsec)


def _pairs_mean(pairs: list[PairSolution], settings: SolveSettings, *, outlier_alpha: float = 0.01):
    """The pairs' robust weighted mean (dzc.zenith.session_mean), its σ floor from their formal σ."""
    floor = float(np.median([math.hypot(p.formal_sigma_latitude_arcsec, p.formal_sigma_longitude_arcsec) for p in pairs]))
    return session_mean([p.astronomical_latitude_deg for p in pairs], [p.astronomical_longitude_deg for p in pairs],
                        weights=_pair_weights(pairs, settings), outlier_alpha=outlier_alpha,
                        floor_arcsec=max(floor, 0.5 * settings.prior_pair_sigma_arcsec / math.sqrt(2)))


def unit_mean(vs) -> np.ndarray:
    v = np.mean(np.asarray(vs, float), axis=0)
    return v / np.linalg.norm(v)


def _frame_outcome(w: FrameWork, fp: FramePlate | None) -> FrameOutcome:
    """A frame's fate: dropped in stage 1, or its plate solution's."""
    if not w.outcome.ok:
        return w.outcome
    return fp.outcome if fp is not None else FrameOutcome.dropped("")


def _no_pair_error(works, plates, session) -> SolveError:
    bad = [(w.info.name, o.reason) for w, fp in zip(works, plates) if not (o := _frame_outcome(w, fp)).ok]
    where = session.frames[0].path.parent
    skipped = getattr(session, "skipped", [])
    also = (f"; {len(skipped)} more skipped while reading, e.g. {Path(skipped[0][0]).name}: {skipped[0][1]}"
            if skipped else "")
    if bad:
        return SolveError(f"no opposite pair could be solved: {len(bad)} of {len(works)} frames dropped, "
                          f"e.g. {bad[0][0]}: {bad[0][1]}{also}", where)
    return SolveError(f"no opposite pair could be solved{also}", where)


def _pair_arrays(pairs: list[PairSolution]):
    """The pairs' values for the uncertainty and the tilt check: axis directions and tilts as
    tangent coordinates (east, north; rad) about their mean, M, axis pixels, tilt half-sums."""
    a = unit_mean([p.axis_dir for p in pairs])
    A = gnomonic(np.array([p.axis_dir for p in pairs]), a)[0]
    _, e, n = tangent_basis(a)
    T = np.array([[p.tilt @ e, p.tilt @ n] if p.tilt is not None else [0.0, 0.0] for p in pairs])
    V = np.array([[p.tilt_half_sum @ e, p.tilt_half_sum @ n] if p.tilt_half_sum is not None else [0.0, 0.0]
                  for p in pairs])
    M = [p.jac for p in pairs]
    P = np.array([p.axis_pixel for p in pairs])
    return A, T, M, P, V


def _uncertainty(pairs: list[PairSolution], mean, settings: SolveSettings, systematic_arcsec: float):
    """The honest σ (dzc.zenith.honest_sigma) of the mean of the used pairs ``pairs``."""
    lat = np.array([p.astronomical_latitude_deg for p in pairs])
    lon = np.array([p.astronomical_longitude_deg for p in pairs])
    between = np.c_[(lat - mean.lat_deg) * 3600.0, east_arc_arcsec(lon, mean.lon_deg, mean.lat_deg)]
    formal = np.array([[p.formal_sigma_latitude_arcsec, p.formal_sigma_longitude_arcsec] for p in pairs])
    within = within_dof = None
    if len(pairs) > 1:
        _, _, M, P, V = _pair_arrays(pairs)
        used_t = np.array([p.tilt_available for p in pairs])
        V = V * used_t[:, None]
        # the axis weights of the common pixel damped by data independent of its residuals: the
        # pairs' scatter between them and the prior
        within, within_dof = within_pair_arcsec(M, P, list(V), between, formal, settings.prior_pair_sigma_arcsec)
    return honest_sigma(between, within, formal, within_dof=within_dof,
                        prior_pair_sigma_arcsec=settings.prior_pair_sigma_arcsec,
                        systematic_arcsec=(systematic_arcsec, systematic_arcsec))


def _tilt_check(pairs: list[PairSolution], works):
    from .zenith import TiltCheck

    with_t = [p for p in pairs if p.tilt is not None]
    frames = sorted({k for p in with_t for k in p.ij})
    tilts = [(works[k].info.tilt_x_arcsec, works[k].info.tilt_y_arcsec) for k in frames]
    if not with_t:
        return TiltCheck(None, None, True, "no readings", checked=False)
    A, T, M, P, V = _pair_arrays(with_t)
    g, sg, dof = tilt_gain(A, T, M, P, V) if len(with_t) >= 2 else (None, None, 0)
    return check_tilt_readings(tilts, g, sg, dof)


def _change_point(P: np.ndarray, min_step: float, k_scatter: float = 10.0):
    """The split of a time-ordered series of 2-vectors with the least scatter of both sides about
    their medians: ``(step between the medians, index of the first of the right side)``, or None
    when the step is not above ``min_step`` and ``k_scatter`` times the scatter.  Only splits
    where every value is nearer its own side's median than the other side's count: one value far
    off (a reading glitch in one frame) at the end of a short side is not a step."""
    best = None
    for s in range(2, len(P) - 1):
        L, R = P[:s], P[s:]
        mL, mR = np.median(L, axis=0), np.median(R, axis=0)
        if np.any(np.hypot(*(L - mL).T) >= np.hypot(*(L - mR).T)) or np.any(np.hypot(*(R - mR).T) >= np.hypot(*(R - mL).T)):
            continue
        res = np.r_[np.hypot(*(L - mL).T), np.hypot(*(R - mR).T)]
        cost = float(res.sum())
        if best is None or cost < best[2]:
            best = (float(np.hypot(*(mL - mR))), s, cost, 1.4826 * float(np.median(res)) + 1e-9)
    if best is None or best[0] <= max(min_step, k_scatter * best[3]):
        return None
    return best[0], best[1]


def _axis_jump(pairs: list[PairSolution], works):
    """Where the set-up changes within the pairs (time order): the rotation axis' pixel jumps (the
    camera moved in its mount) or the tiltmeter's zero offset jumps (half the sum of a pair's
    readings; the meter was re-mounted or re-zeroed).  ``(first frame of the new part, why)`` or None."""
    if len(pairs) < 4:
        return None
    order = np.argsort([works[p.ij[0]].info.t_mid.jd for p in pairs])
    P = np.array([p.axis_pixel for p in pairs])[order]
    cp = _change_point(P, AXIS_JUMP_PX)
    if cp is not None:
        first = works[pairs[order[cp[1]]].ij[0]].info      # the new part begins with the first pair after the jump
        return first, f"the rotation axis' pixel jumps by {cp[0]:.1f} px at {first.name} (the camera moved in its mount)"
    infos = [(works[p.ij[0]].info, works[p.ij[1]].info) for p in pairs]
    if all(a.has_tilt and b.has_tilt for a, b in infos):
        Z = np.array([[(a.tilt_x_arcsec + b.tilt_x_arcsec) / 2, (a.tilt_y_arcsec + b.tilt_y_arcsec) / 2]
                      for a, b in infos])[order]
        cp = _change_point(Z, TILT_ZERO_JUMP_ARCSEC)
        if cp is not None:
            first = works[pairs[order[cp[1]]].ij[0]].info
            return first, f"the tiltmeter's zero offset jumps by {cp[0]:.1f}\" at {first.name} (re-mounted or re-zeroed)"
    return None


def _cycles(pairs: list[PairSolution], settings: SolveSettings, systematic: float) -> list[dict]:
    """The per-cycle time series of a long occupation: consecutive groups of CYCLE_PAIRS pairs."""
    from astropy.time import Time

    out = []
    for c0 in range(0, len(pairs), CYCLE_PAIRS):
        grp = [p for p in pairs[c0:c0 + CYCLE_PAIRS] if p.used]
        if not grp:
            continue
        m = _pairs_mean(grp, settings, outlier_alpha=0.0)
        unc = _uncertainty(grp, m, settings, systematic)
        ep = Time([p.epoch_utc for p in grp], scale="utc")
        out.append({"index": len(out) + 1, "epoch_utc": Time(np.mean(ep.jd), format="jd", scale="utc").isot,
                    "pairs_used": len(grp), "first_frame": grp[0].frames[0], "last_frame": grp[-1].frames[1],
                    "astronomical_latitude_deg": m.lat_deg, "astronomical_longitude_deg": m.lon_deg,
                    "sigma_latitude_arcsec": unc.sigma_lat_arcsec, "sigma_longitude_arcsec": unc.sigma_lon_arcsec})
    return out


# --------------------------------------------------------------------------- the result of one part

def _session_sigma(pairs: list[PairSolution], mean, settings: SolveSettings, warnings: list[str]):
    """The honest σ of the session mean and the systematic part of it (an assumed level counts
    when a pair that is used lacks the tilt correction; an uncorrected pair rejected as an
    outlier does not make the others' σ larger): ``(Uncertainty, systematic arcsec)``."""
    assume = settings.assume_level_arcsec
    uncorrected = [p for p in pairs if not p.tilt_available]
    used = [p for p in pairs if p.used]
    uncorrected_used = [p for p in used if not p.tilt_available]
    systematic = float(assume) if (uncorrected_used and assume is not None) else 0.0
    if uncorrected and assume is not None:
        if uncorrected_used:
            warnings.append(f"{len(uncorrected_used)} of {len(used)} pairs used are not tilt-corrected: σ "
                            f"includes the assumed level of {assume:g}\" per axis")
        else:
            warnings.append(f"{len(uncorrected)} of {len(pairs)} pairs are not tilt-corrected and were rejected "
                            "as outliers: σ does not include the assumed level")
    unc = _uncertainty(used, mean, settings, systematic)
    n_used = mean.n_used
    if n_used < 3:
        warnings.append(f"only {n_used} opposite pair{'s' if n_used > 1 else ''}: σ rests mostly on the a-priori "
                        f"per-pair σ ({settings.prior_pair_sigma_arcsec:g}\"), not on a measured scatter")
    if not unc.pooled and unc.anisotropy_p is not None:
        warnings.append(f"the pairs scatter differently in latitude and longitude (F-test p = {unc.anisotropy_p:.3f}): "
                        "σ per axis (timing errors show in longitude only)")
    return unc, systematic


def _session_result(part: _Part, plates, pairs: list[PairSolution], mean, check, timing) -> SessionResult:
    """Σ, the joint adjustment, ξ/η, the cycles and the warnings of a solved part → its result."""
    works, settings, warnings = part.works, part.settings, part.warnings
    ins = instrument_of(settings)
    _remove_reference_bias(ins, pairs, mean)
    unc, systematic = _session_sigma(pairs, mean, settings, warnings)
    _add_instrument_sigma(ins, unc, [p for p in pairs if p.used])
    _clock_step(works, pairs, mean, unc, warnings)
    joint = _joint(plates, works, pairs, mean, warnings, use_tilt=check.ok, instrument=ins)
    _unchecked_tilt(check, pairs, unc, ins, warnings)
    ok_frames = [k for k, p in enumerate(plates) if p is not None and p.plate is not None]
    site = _mean_site([works[k].info for k in ok_frames] or [part.session.frames[0]])
    xi, eta = deflection_arcsec(mean.lat_deg, mean.lon_deg, site[0], site[1])
    xi, eta = _plausible(xi, eta, mean, works, settings, warnings)
    _check_scale(works, plates, ok_frames, warnings)
    n_blind = sum(1 for w in works if w.outcome.ok and (w.ident.get("blind") or {}).get("ok"))
    if n_blind:
        warnings.append(f"{n_blind} of {len(works)} frames identified without a prior (blind identification): "
                        "the local identification about the header position failed")
    cycles = _cycles(pairs, settings, systematic) if len(pairs) > CYCLE_PAIRS else []
    series = _night_series(cycles, unc, warnings)
    bad_pairs = [f"{p.frames[0]}+{p.frames[1]}" for p in pairs if not p.used]
    if bad_pairs:
        warnings.append(f"pairs rejected as outliers: {', '.join(bad_pairs)}")
    eop_info = part.eop.at(part.session.frames[0].t_mid)
    if getattr(eop_info, "predicted", False):
        warnings.append("UT1 and polar motion are IERS predictions for these epochs: reprocess when final values exist")
    frames_out = [_frame_dict(w, plates[k]) for k, w in enumerate(works)]
    dropped = [f"{w.info.name} ({w.outcome.reason})" for w in works if not w.outcome.ok]
    if dropped:
        warnings.append(f"frames dropped: {'; '.join(dropped)}")
    data = {**_result_head(part, [works[k].info.t_mid for k in ok_frames]),
            **_position(mean, unc, site, xi, eta), **model_values(site),
            "pairs_used": mean.n_used, "frames_used": len(ok_frames),
            "frames_dropped": len(works) - len(ok_frames) + len(part.session.skipped),
            "frames_skipped": [{"file": Path(f).name, "reason": why} for f, why in part.session.skipped],
            "tilt": _tilt_summary(pairs, settings, check), "joint": joint,
            "pairs": [p.to_dict() for p in pairs], "cycles": cycles, "time_series": series, "frames": frames_out,
            **_provenance(part, eop_info), "timing_s": _timing(works, timing)}
    return SessionResult(data=data, works=works, plates=plates, defect_map=part.defects, pairs=pairs)


def model_values(site) -> dict:
    """The gravity-field model's deflection at the station (``model_xi_arcsec``,
    ``model_eta_arcsec``, ``model_name``; docs/geoid.md): EGM2008 when the optional extra
    ``dzc[geoid]`` is installed, else None (the report says how to get it)."""
    from .geoid import GeoidUnavailable, model_deflection

    try:
        m = model_deflection(site[0], site[1], site[2])
    except GeoidUnavailable:
        return {"model_xi_arcsec": None, "model_eta_arcsec": None, "model_name": None}
    return {k: m[k] for k in ("model_xi_arcsec", "model_eta_arcsec", "model_name")}


def _night_series(cycles: list[dict], unc, warnings: list[str]) -> dict | None:
    """The cycles' trend test and correlated σ (:mod:`dzc.timeseries`); the session's σ raised to
    the cycles' σ of the mean where that is larger (errors correlated from cycle to cycle)."""
    from .timeseries import night_series

    from .timeseries import MIN_CYCLES_SIGMA

    series = night_series(cycles)
    if series is None:
        return None
    raised = []
    for axis, attr in (("latitude", "sigma_lat_arcsec"), ("longitude", "sigma_lon_arcsec")):
        s = series[f"sigma_{axis}_arcsec"]
        if len(cycles) >= MIN_CYCLES_SIGMA and s > getattr(unc, attr):
            setattr(unc, attr, s)
            raised.append(axis)
        if series[f"trend_detected_{axis}"]:
            warnings.append(f"the per-cycle {axis}s drift by {series[f'trend_{axis}_arcsec_per_hour']:+.3f}\"/h "
                            f"(p = {series[f'trend_p_{axis}']:.1e}): anomalous refraction changing over the night?")
    if raised and unc.sigma_arcsec is not None:
        unc.sigma_arcsec = max(unc.sigma_lat_arcsec, unc.sigma_lon_arcsec)
    series["session_sigma_raised"] = raised
    return series


def _remove_reference_bias(ins, pairs: list[PairSolution], mean) -> None:
    """The reference station's constant biases taken out of the pairs and their mean."""
    if ins is None or ins.bias_lat_arcsec is None:
        return
    for p in pairs:
        p.astronomical_latitude_deg, p.astronomical_longitude_deg = ins.position(p.astronomical_latitude_deg,
                                                                                 p.astronomical_longitude_deg)
    mean.lat_deg, mean.lon_deg = ins.position(mean.lat_deg, mean.lon_deg)


#: a step in the pairs' longitudes is looked for above this size (arc) ...
CLOCK_STEP_MIN_ARCSEC = 0.3
#: ... and reported when the two sides differ beyond Student's t at this false-alarm probability
#: (two-sided, Bonferroni over the splits tried)
CLOCK_STEP_ALPHA = 1e-3


def longitude_step(d_arcsec, t_s=None) -> tuple[float, int] | None:
    """A step in a time-ordered series of the pairs' longitudes (arc, ″; epochs ``t_s``, default
    evenly spaced): ``(step, index of the first pair after it)``, the step the mean after minus
    the mean before, or None.  The split is :func:`_change_point`'s (each side ≥ 2 pairs, every
    pair nearer its own side); it counts when the sides' means differ by Student's t beyond
    ``CLOCK_STEP_ALPHA`` with the pooled within-side scatter, by more than
    ``CLOCK_STEP_MIN_ARCSEC``, and when a step fits the series at least twice as well (sum of
    squares) as a straight line in time (a drift over a long occupation is no step)."""
    from scipy.special import stdtrit

    d = np.asarray(d_arcsec, float)
    n = len(d)
    if n < 5:
        return None
    cp = _change_point(np.column_stack([d, np.zeros(n)]), CLOCK_STEP_MIN_ARCSEC, k_scatter=3.0)
    if cp is None:
        return None
    L, R = d[:cp[1]], d[cp[1]:]
    dof = n - 2
    sw = math.sqrt((float(np.sum((L - L.mean()) ** 2)) + float(np.sum((R - R.mean()) ** 2))) / dof)
    step = float(R.mean() - L.mean())
    t = abs(step) / max(sw * math.sqrt(1.0 / len(L) + 1.0 / len(R)), 1e-12)
    if t <= float(stdtrit(dof, 1.0 - CLOCK_STEP_ALPHA / (2.0 * (n - 3)))) or abs(step) <= CLOCK_STEP_MIN_ARCSEC:
        return None
    tt = np.arange(n, dtype=float) if t_s is None else np.asarray(t_s, float)
    X = np.column_stack([np.ones(n), tt - tt.mean()])
    line = d - X @ np.linalg.lstsq(X, d, rcond=None)[0]
    if 2.0 * sw * sw * dof >= float(line @ line):
        return None
    return step, cp[1]


def _clock_step(works: list[FrameWork], pairs: list[PairSolution], mean, unc, warnings: list[str]) -> None:
    """A step in the used pairs' longitudes alone (their latitudes do not show it) is what a clock
    that jumped during the session makes (Λ changes by −15.04″·cos φ per second late): the σ of
    Λ gains half the step (the mean lies between the two sides and either may be the right one),
    and a warning gives it and the time it equals."""
    from .trajectory import EARTH_ROTATION_RATE_RAD_PER_S

    used = [p for p in pairs if p.used]
    if len(used) < 5:
        return
    t0 = works[0].info.t_mid
    t_s = np.array([0.5 * ((works[i].info.t_mid - t0).sec + (works[j].info.t_mid - t0).sec) for i, j in
                    (p.ij for p in used)])               # the pairs' epochs (s)
    order = np.argsort(t_s, kind="stable")
    used = [used[k] for k in order]
    c = math.cos(math.radians(mean.lat_deg))
    d = [((p.astronomical_longitude_deg - mean.lon_deg + 180.0) % 360.0 - 180.0) * 3600.0 * c for p in used]
    got = longitude_step(d, t_s[order])
    if got is None:
        return
    step, k = got
    half = abs(step) / 2.0
    late_s = -step / (EARTH_ROTATION_RATE_RAD_PER_S * ARCSEC_PER_RAD * c)
    unc.sigma_lon_arcsec = math.hypot(unc.sigma_lon_arcsec, half)
    unc.systematic_lon_arcsec = math.hypot(unc.systematic_lon_arcsec, half)
    if unc.sigma_arcsec is not None:
        unc.sigma_arcsec = max(unc.sigma_lat_arcsec, unc.sigma_lon_arcsec)
    warnings.append(f"the pairs' longitudes step by {step:+.2f}″ from the pair of {used[k].frames[0]} on (as time "
                    f"stamps {late_s:+.3f} s late from there would make: a clock that jumped?): Λ is the mean of both "
                    f"sides and its σ includes half the step ({half:.2f}″)")


def _add_instrument_sigma(ins, unc, used: list[PairSolution]) -> None:
    """The instrument calibration's own σ added in quadrature (not reduced by averaging:
    systematic): the reference biases' σ and the tiltmeter calibration's σ on this tilt."""
    if ins is None:
        return
    tilt = float(np.mean([math.hypot(p.tilt_correction_lat_arcsec, p.tilt_correction_lon_arcsec)
                          for p in used if p.tilt_available] or [0.0]))
    st = ins.tilt_sigma_arcsec(tilt)
    sl = math.hypot(ins.sigma_bias_lat_arcsec if ins.bias_lat_arcsec is not None else 0.0, st)
    so = math.hypot(ins.sigma_bias_lon_arcsec if ins.bias_lat_arcsec is not None else 0.0, st)
    if sl == 0.0 and so == 0.0:
        return
    unc.sigma_lat_arcsec = math.hypot(unc.sigma_lat_arcsec, sl)
    unc.sigma_lon_arcsec = math.hypot(unc.sigma_lon_arcsec, so)
    unc.systematic_lat_arcsec = math.hypot(unc.systematic_lat_arcsec, sl)
    unc.systematic_lon_arcsec = math.hypot(unc.systematic_lon_arcsec, so)
    if unc.sigma_arcsec is not None:
        unc.sigma_arcsec = max(unc.sigma_lat_arcsec, unc.sigma_lon_arcsec)


def _result_head(part: _Part, used_times) -> dict:
    from astropy.time import Time

    source = part.source
    epoch = Time(np.mean([t.jd for t in used_times]), format="jd", scale="utc").isot if used_times else None
    return {"software_version": __version__, "created_utc": Time.now().utc.isot[:19] + "Z",
            "session": str(Path(source) if isinstance(source, (str, os.PathLike)) else part.session.frames[0].path.parent),
            "pixel_origin": 0, "epoch_utc": epoch}


def _position(mean, unc, site, xi, eta) -> dict:
    """The result's Φ, Λ, their σ's and the deflection of the vertical (docs/result.md)."""
    return {
        "astronomical_latitude_deg": mean.lat_deg, "astronomical_longitude_deg": mean.lon_deg,
        "sigma_latitude_arcsec": unc.sigma_lat_arcsec, "sigma_longitude_arcsec": unc.sigma_lon_arcsec,
        "sigma_arcsec": unc.sigma_arcsec, "uncertainty": unc.to_dict(),
        "scatter_sigma_latitude_arcsec": mean.sigma_lat_arcsec, "scatter_sigma_longitude_arcsec": mean.sigma_lon_arcsec,
        "pair_std_latitude_arcsec": mean.std_lat_arcsec, "pair_std_longitude_arcsec": mean.std_lon_arcsec,
        "formal_sigma_latitude_arcsec": unc.formal_lat_arcsec, "formal_sigma_longitude_arcsec": unc.formal_lon_arcsec,
        "geodetic_latitude_deg": site[0], "geodetic_longitude_deg": site[1], "geodetic_height_m": site[2],
        "xi_arcsec": xi, "eta_arcsec": eta,
    }


#: a frame whose ROTATANG is further than this from the turn its plate shows is re-paired by the plate
ENCODER_CHECK_DEG = 5.0


def _plate_turns_deg(works: list[FrameWork]):
    """Each frame's turn as its first plate shows it: ``(frame indices, ROTATANG, turn implied by
    the plate, plate − ROTATANG offset)`` with the direction (±1: the image turns with or against
    ROTATANG; a mirrored camera turns the other way) and offset that most frames agree with; None
    with fewer than 4 frames having both."""
    from .geometry import wrap_deg

    ks = [k for k, w in enumerate(works) if w.outcome.ok and w.plate0 is not None and w.plate0.plate is not None
          and w.info.rotation_deg is not None]
    if len(ks) < 4:
        return None
    R = np.array([works[k].info.rotation_deg for k in ks])
    psi = np.array([works[k].plate0.plate.rotation_deg for k in ks])   # position angle of image +y at the tangent point
    best = None
    for d in (1.0, -1.0):
        off = wrap_deg(psi - d * R)
        # the offset most frames agree with: the frame offset with the least absolute deviation of all
        cost = [float(np.abs(wrap_deg(off - o)).sum()) for o in off]
        o = float(off[int(np.argmin(cost))])
        res = wrap_deg(off - o)
        if best is None or float(np.median(np.abs(res))) < best[0]:
            best = (float(np.median(np.abs(res))), d, o, res)
    _, d, o, res = best
    implied = np.mod(d * (psi - o), 360.0)   # ROTATANG that the plate implies
    return ks, R, implied, res


def _pairs_by_plates(part: _Part) -> Session:
    """ROTATANG checked against the frames' plates: a frame turned by more than ENCODER_CHECK_DEG
    from what its header says (a wrong encoder reading, or a label swapped with another frame's)
    is paired by the turn its plate shows, with a warning; the other frames keep their pairs.
    When more than a quarter of the frames disagree, nothing is changed (a warning says so)."""
    session = part.session
    got = _plate_turns_deg(part.works)
    if got is None:
        return session
    ks, R, implied, res = got
    bad = [i for i in range(len(ks)) if abs(res[i]) > ENCODER_CHECK_DEG]
    if not bad:
        return session
    names = ", ".join(f"{part.works[ks[i]].info.name} (ROTATANG {R[i]:.1f}°, its plate {implied[i]:.1f}°)" for i in bad[:4])
    if len(bad) > len(ks) // 4:
        part.warnings.append(f"ROTATANG disagrees with the plates' turn in {len(bad)} of {len(ks)} frames by more than "
                             f"{ENCODER_CHECK_DEG:g}°: {names}{'…' if len(bad) > 4 else ''}; paired by ROTATANG")
        return session
    from .frames import pair_frames

    rot = [f.rotation_deg for f in session.frames]
    for i in bad:
        rot[ks[i]] = float(implied[i])
    pairs = pair_frames(session.frames, rot)
    part.warnings.append(f"ROTATANG of {len(bad)} frame(s) disagrees with the turn of their plates by more than "
                         f"{ENCODER_CHECK_DEG:g}° (a wrong encoder reading?): {names}; paired by the plates' turn")
    return Session(frames=session.frames, pairs=pairs, warnings=session.warnings, skipped=session.skipped)


def _unpaired(works: list[FrameWork], session: Session, warnings: list[str]) -> None:
    """Warn about the solved frames of the part that are in no opposite pair (no free frame at
    ROTATANG + 180° ± 2°: a frame missing, or a wrong ROTATANG), which the session does not use."""
    paired = {k for ij in session.pairs for k in ij}
    lone = [w.info for k, w in enumerate(works) if k not in paired and w.outcome.ok]
    if lone:
        rot = lambda r: "no ROTATANG" if r is None else f"ROTATANG {r:.1f}°"   # noqa: E731
        names = ", ".join(f"{f.name} ({rot(f.rotation_deg)})" for f in lone[:4]) + ("…" if len(lone) > 4 else "")
        warnings.append(f"{len(lone)} frame(s) left without an opposite frame to pair with (ROTATANG 180° ± "
                        f"{OPPOSITE_TOLERANCE_DEG:g}° apart), not used: {names}")


def _unchecked_tilt(check, pairs: list[PairSolution], unc, ins, warnings: list[str]) -> None:
    """Warn when tilt readings that could not be checked (:func:`dzc.zenith.check_tilt_readings`:
    the tilt stayed the same) moved the plumb line by more than 1.5 σ: a meter with reversed
    signs would then put Φ, Λ beyond 3 σ off, twice the correction.  A determined tiltmeter
    calibration (``--instrument``) has checked the meter's signs and axes: no warning."""
    if check.checked or (ins is not None and ins.tilt_matrix is not None):
        return
    used = [p for p in pairs if p.used and p.tilt_available]
    if not used:
        return
    c = np.mean([[p.tilt_correction_lat_arcsec, p.tilt_correction_lon_arcsec] for p in used], axis=0)
    size = float(math.hypot(c[0], c[1]))
    if 2.0 * size <= 3.0 * max(unc.sigma_lat_arcsec, unc.sigma_lon_arcsec):
        return
    warnings.append(f"the tilt readings could not be checked against the astrometric axis ({check.reason}): Φ, Λ "
                    f"rely on TILTX/TILTY being along image +x, +y with the signs of docs/frames.md; they moved the "
                    f"plumb line by {size:.1f}″, so a meter with reversed "
                    f"signs or turned axes would put Φ, Λ up to {2 * size:.1f}″ off (calibrate it once: dzc calibrate, "
                    "docs/calibration.md, and solve with --instrument)")


def _tilt_summary(pairs: list[PairSolution], settings: SolveSettings, check) -> dict:
    n_unc = sum(1 for p in pairs if not p.tilt_available)
    source = "header" if not n_unc else ("header and assumed level" if n_unc < len(pairs) else "assumed level")
    return {"source": source, "assume_level_arcsec": settings.assume_level_arcsec,
            "pairs_corrected": len(pairs) - n_unc, "check": check.to_dict()}


def _provenance(part: _Part, eop_info) -> dict:
    """Defects, calibration, warnings, catalogue, EOP, meteo and settings of the result."""
    calib = _calibration(part.settings)
    meteo_sources = sorted({_atmosphere(f)[1] for f in part.session.frames})
    return {
        "defects": part.defects.summary() if part.defects is not None else {"source": "off"},
        "calibration": calib.to_dict() if calib is not None else None,
        "instrument_calibration": _instrument_record(part),
        "warnings": part.warnings,
        "catalog": {k: v for k, v in part.cat.describe().items() if isinstance(v, (str, int, float, bool)) or v is None},
        "eop": {"source": getattr(eop_info, "source", "astropy-iers-data"), "predicted": bool(getattr(eop_info, "predicted", False))},
        "meteo": {"source": "; ".join(meteo_sources)},
        "settings": part.settings.to_dict(),
    }


def _instrument_record(part: _Part) -> dict | None:
    """The result's ``instrument_calibration`` (docs/result.md), and a warning when the camera
    model overrides the settings' plate model."""
    ins = instrument_of(part.settings)
    if ins is None:
        return None
    if ins.camera is not None and part.settings.plate_model != SolveSettings.plate_model:
        part.warnings.append(f"--plate-model {part.settings.plate_model} not used: the instrument's camera model is, "
                             f"with the {ins.camera.plate_model} model per frame")
    return ins.record()


def _timing(works, timing) -> dict:
    t_start, t_stage1, t_sol, t_stage2 = timing
    return {"total": time.perf_counter() - t_start, "frames": t_stage1 - t_start, "solution": t_stage2 - t_sol,
            "per_frame": {k: float(np.sum([w.timing_s.get(k, 0.0) for w in works]))
                          for k in ("read", "extract", "catalog", "identify", "plate")}}


def _mean_site(infos) -> tuple[float, float, float]:
    """The frames' mean geodetic position (SITELAT, SITELONG, SITEELEV)."""
    v = unit_mean([unit_from_lonlat_deg(f.site_lon_deg, f.site_lat_deg) for f in infos])
    lon, lat = lonlat_deg(v)
    return lat, lon, float(np.mean([f.site_height_m for f in infos]))


def _joint(plates, works, pairs: list[PairSolution], mean, warnings, use_tilt: bool = True, instrument=None) -> dict | None:
    """The joint adjustment of all frames (a check on the pairs' mean); the tilt readings only
    when they are used (``use_tilt``)."""
    ok_frames = [k for k, p in enumerate(plates) if p is not None and p.plate is not None]
    if len(ok_frames) < 3:
        return None
    maps = [plates[k].plate.pixel_to_dir for k in ok_frames]
    tilts = [((works[k].info.tilt_x_arcsec, works[k].info.tilt_y_arcsec) if works[k].info.has_tilt and use_tilt else None)
             for k in ok_frames]
    try:
        j = joint_adjustment(maps, (pairs[0].axis_x_px, pairs[0].axis_y_px), tilts_arcsec=tilts if all(tilts) else None)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError, DzcError) as exc:  # the pair solution stands on its own
        warnings.append(f"joint adjustment failed: {exc}")
        return None
    lat, lon = instrument.position(j.lat_deg, j.lon_deg) if instrument is not None else (j.lat_deg, j.lon_deg)
    d_lat = (lat - mean.lat_deg) * 3600.0
    d_lon = float(east_arc_arcsec(lon, mean.lon_deg, mean.lat_deg))
    return {"astronomical_latitude_deg": lat, "astronomical_longitude_deg": lon,
            "sigma_latitude_arcsec": j.sigma_lat_arcsec, "sigma_longitude_arcsec": j.sigma_lon_arcsec,
            "axis_x_px": float(j.pixel[0]), "axis_y_px": float(j.pixel[1]), "frames": len(ok_frames),
            "rms_arcsec": j.rms_arcsec,
            "minus_pair_mean_latitude_arcsec": d_lat, "minus_pair_mean_longitude_arcsec": d_lon}


def _plausible(xi: float, eta: float, mean, works, settings: SolveSettings, warnings: list[str]):
    """ξ, η, or (None, None) with a warning when the header (geodetic) position cannot be right:
    |ξ| or |η| beyond ``max_deflection_arcsec``, or the header further from the solved zenith than
    the local identification's window (paper 000, eq. 15)."""
    from .fov import field_of_view

    lim = settings.max_deflection_arcsec
    off = math.hypot(xi, eta)
    f0 = works[0].info
    fov = field_of_view(pixels_x=f0.naxis1, pixels_y=f0.naxis2, pixel_size_x_um=f0.pixel_size_x_um,
                        pixel_size_y_um=f0.pixel_size_y_um, focal_length_mm=f0.focal_length_mm, latitude_deg=mean.lat_deg)
    window = max(fov.approx_max_lat_error_deg, 0.5) * 3600.0
    if abs(xi) <= lim and abs(eta) <= lim and off <= window:
        return xi, eta
    txt = f"{off / 3600.0:.1f}°" if off >= 3600.0 else f"{off:.0f}\""
    why = (f"beyond the identification window ({window / 3600:.2f}°)" if off > window else
           f"|ξ| or |η| > {lim:g}\" (--max-deflection; no deflection of the vertical on Earth is that large)")
    warnings.append(f"the header position SITELAT/SITELONG is {txt} from the astronomical position, {why}: ξ, η are "
                    f"not reported (they need a trustworthy geodetic position); {_longitude_only_note(xi, eta, mean, lim)}")
    return None, None


#: the fitted plate scale may differ this much from the header's (FOCALLEN, XPIXSZ/YPIXSZ) before a
#: warning says so: the local identification holds to ±SCALE_TOLERANCE (6 %) and then fails on every
#: frame, so a wrong FOCALLEN is worth correcting well before
SCALE_WARN_FRACTION = 0.02


def _check_scale(works, plates, ok_frames, warnings: list[str]) -> None:
    """A warning when the plates' median scale is more than SCALE_WARN_FRACTION from the header's."""
    if not ok_frames:
        return
    fitted = float(np.median([plates[k].plate.scale_arcsec_per_px for k in ok_frames]))
    info = works[ok_frames[0]].info
    nominal = math.sqrt(info.pixel_scale_x_arcsec * info.pixel_scale_y_arcsec)
    rel = fitted / nominal - 1.0
    if abs(rel) > SCALE_WARN_FRACTION:
        from .identify import SCALE_TOLERANCE

        warnings.append(f"the plate scale is {fitted:.4f}\"/px, {rel:+.1%} from the {nominal:.4f}\"/px of FOCALLEN "
                        f"{info.focal_length_mm:g} mm and XPIXSZ {info.pixel_size_x_um:g} µm: with these pixels the focal "
                        f"length is {info.focal_length_mm * nominal / fitted:.1f} mm; correct FOCALLEN (beyond "
                        f"±{SCALE_TOLERANCE * 100:g} % the identification fails)")


def _longitude_only_note(xi_arcsec: float, eta_arcsec: float, mean, lim_arcsec: float) -> str:
    """"Φ, Λ stand", or, when the difference is in longitude alone (|ξ| plausible), what it would be
    as a clock error: Λ comes from the stars and DATE-OBS, and a time stamp Δt late makes Λ
    smaller by ω·Δt (ω the Earth's rotation rate, 15.04″ of longitude per second).  GPS time in
    DATE-OBS instead of UTC shows as ~+18 s (more or less the deflection's own η/cos φ / ω), a
    time zone as whole hours."""
    if abs(xi_arcsec) > lim_arcsec:
        return "Φ, Λ stand"
    from .trajectory import EARTH_ROTATION_RATE_RAD_PER_S

    d_lon_rad = math.radians(eta_arcsec / 3600.0) / max(math.cos(math.radians(mean.lat_deg)), 1e-6)
    dt_s = -d_lon_rad / EARTH_ROTATION_RATE_RAD_PER_S        # DATE-OBS minus the true time that fits
    dt = f"{dt_s / 3600.0:+.2f} h" if abs(dt_s) >= 1800.0 else f"{dt_s:+.1f} s"
    return (f"Φ stands; the difference is in longitude alone (ξ {xi_arcsec:+.1f}\"), as a wrong SITELONG or "
            f"time stamps {dt} off would make: if DATE-OBS is not UTC (GPS time runs 18 s ahead, TAI 37 s; a "
            "time zone whole hours), Λ is wrong as well")


def _frame_dict(w: FrameWork, fp: FramePlate | None) -> dict:
    from .extract import FLAG_SUSPECT

    info = w.info
    status = str(_frame_outcome(w, fp))
    n_filled = int(fp.filled.sum()) if fp is not None else 0
    d = {
        "file": info.name, "t_mid_utc": info.t_mid.isot, "rotation_deg": info.rotation_deg,
        "naxis1": info.naxis1, "naxis2": info.naxis2,
        "stars_detected": (int(np.count_nonzero((w.stars["flags"] & FLAG_SUSPECT) == 0)) if len(w.stars) else 0)
                          + int((w.extraction or {}).get("not_measured") or 0),   # measured or not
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
