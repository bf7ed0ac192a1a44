"""The session simulator: realistic zenith-camera frames with a known plumb line.

The forward model is written independently of the solver (the solver is its inverse):

1. **Site and plumb line.**  Geodetic φ, λ, h (GNSS) and the deflection of the vertical ξ, η
   give the plumb line Φ = φ + ξ, Λ = λ + η / cos φ.

2. **Apparent places through astropy's own chain** (not dzc.apparent's ERFA code):
   ``SkyCoord(ra, dec, pm, distance=1/parallax, obstime=ref. epoch).apply_space_motion(t)``
   → ``AltAz(obstime=t, location=EarthLocation.from_geodetic(Λ, Φ, h), pressure, temperature,
   relative_humidity, obswl)``.  *The trick:* the location is put at the **astronomical**
   coordinates (Φ, Λ), so astropy's "up" (the ellipsoid normal at the location) is the plumb
   line, and its refraction acts about the plumb line as it does in nature.  The location moves
   by ~300 m per 10" of deflection, which changes diurnal aberration and parallax negligibly.
   The star's direction in ITRS is then s = cos(alt)·(sin(az)·E + cos(az)·N) + sin(alt)·U with
   the local frame E, N, U built from (Φ, Λ) exactly as in docs/architecture.md.  All stars of a
   frame and its sub-epochs (start, middle, end of the exposure) go through one vectorised
   astropy call; positions along the trail are interpolated (quadratic in time) between them.

3. **Instrument.**  Rotation axis A = U tilted by (``axis_tilt_east_arcsec``,
   ``axis_tilt_north_arcsec``) plus a small random wobble per frame (the whole instrument tilts
   with it, which is what the tiltmeter measures); the optical axis O is offset from A by
   arcminutes (instrument-fixed); the principal point (where O falls) is offset from the sensor
   centre; the sensor has an arbitrary azimuth zero and a parity (+1: the sky as seen from
   below, i.e. +x = west when +y = north; −1: mirrored).  Pixels: gnomonic projection about O
   with focal length f and the pixel sizes, plus radial distortion x' = x·(1 + k1·r²) with k1
   chosen from the displacement at the sensor corner, and optional Brown–Conrady decentering
   (``distortion_p1``, ``distortion_p2``, fixed to the sensor; :func:`decentering`).  For a frame
   whose true turn is θ the whole camera is the camera at θ = 0 turned about A by θ **clockwise
   seen from above** (north through east), i.e. by −θ about A in the right-handed sense;
   ``ROTATANG`` = θ + e·sin(θ − φ) (encoder eccentricity, default e = 0) + encoder noise.
   Tiltmeter: TILTX, TILTY = diag(sx, sy)·R(α)·(tx, ty) + zero + noise, (tx, ty) = (A − U)·(ux, uy)
   (calibration errors ``tilt_scale_x/y``, ``tilt_axes_angle_deg``; defaults 1, 1, 0: exact).

4. **Pixels.**  Stars from the catalogue plus fainter non-catalogue stars (random, fixed on the
   sky for the session, counts scaled from the catalogue's own density), trailed (sub-steps),
   pixel-integrated Gaussian or Moffat PSF with optional defocus, exact photon/read noise, bias,
   gain, full-well/ADC clipping (no blooming), sky with a gradient, hot pixels fixed on the
   sensor, cosmic rays, seeing-induced whole-frame image motion (random per image axis, or —
   ``image_motion_east/north_arcsec`` — drawn on the sky along local east/north and projected
   through the frame's pose), cloud masks, tiltmeter and meteo keywords (see
   :mod:`dzc.simulate_render` for the pixel kernels).  ``timing_jitter_s``, ``clock_offset_s``:
   the written DATE-OBS is the true start plus the constant offset plus a random clock error
   (own stream); stars are rendered at the true epochs.

5. **Detector defects** (``defects``: none | typical | harsh, and the ``defect_*`` fields):
   extra hot pixels, pixels stuck at a fixed level or at the ADC maximum, warm clusters, hot
   and cold columns, satellite trails, more cosmic rays, bleeding of charge above a lower full
   well, vignetting, amplifier glow and a bias offset per frame.  Each kind has its own random
   stream, and the frame is rendered on top of its defect-free twin (the same session with
   ``defects="none"``, which is bit-identical to the renderer without defects): pixels no
   defect touches keep the twin's values exactly (see :class:`dzc.simulate_render.DefectNoise`).

Conventions: pixel origin 0 = centre of the first pixel, x = column, y = row; east-positive
longitudes; ITRS unit vectors.  Library errors are :class:`dzc.errors.DzcError`.
"""
from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from ._io import write_json_atomic
from .errors import CatalogError, DzcError, EOPError, SessionError
from . import simulate_render as sr

log = logging.getLogger(__name__)

__all__ = [
    "SimConfig",
    "PRESETS",
    "SessionSimulator",
    "CameraPose",
    "decentering",
    "simulate_session",
    "render_frame",
    "synthetic_catalog",
    "rotation_angles_deg",
    "plumb_line_deg",
    "local_frame",
]

ARCSEC = math.pi / (180.0 * 3600.0)
ARCMIN = 60.0 * ARCSEC
#: Earth's rotation rate relative to the stars (rad/s), for the trailing margin only
_SIDEREAL_RATE = 7.2921150e-5

#: sensor presets: same 3.5° field; "small" for fast tests
PRESETS: dict[str, dict[str, Any]] = {
    "kaf16803": dict(nx=4096, ny=4096, pixel_size_x_um=9.0, pixel_size_y_um=9.0,
                     focal_length_mm=600.0, psf_fwhm_arcsec=8.0, gain_e_per_adu=1.5,
                     read_noise_e=9.0, full_well_e=100000.0),
    "small": dict(nx=1024, ny=1024, pixel_size_x_um=36.0, pixel_size_y_um=36.0,
                  focal_length_mm=600.0, psf_fwhm_arcsec=30.0, gain_e_per_adu=6.0,
                  read_noise_e=18.0, full_well_e=400000.0),
}

SCHEMES = ("cycle16", "cycle8", "pairs", "list")

#: detector-defect presets (``SimConfig.defects``).  A count given as (per Mpx, minimum) scales
#: with the sensor's pixel count: round(max(minimum, per_Mpx * Mpx)); every value can be
#: overridden by the SimConfig field of the same name (``--set defect_hot_pixels=500``).
DEFECT_PRESETS: dict[str, dict[str, Any]] = {
    "none": dict(defect_hot_pixels=0, defect_hot_rate_e_per_s=0.0, defect_fixed_pixels=0,
                 defect_saturated_pixels=0, defect_warm_clusters=0, defect_warm_rate_e_per_s=0.0,
                 defect_hot_columns=0, defect_hot_column_adu=0.0, defect_cold_columns=0,
                 defect_trail_fraction=0.0, defect_trails_per_frame=0, defect_trail_e_per_px=0.0,
                 defect_cosmics_per_frame=0.0, defect_full_well_e=0.0, defect_blooming=False,
                 defect_vignetting=0.0, defect_glow_e_per_s=0.0, defect_bias_jitter_adu=0.0),
    "typical": dict(defect_hot_pixels=(15.0, 150), defect_hot_rate_e_per_s=200.0, defect_fixed_pixels=(3.0, 30),
                    defect_saturated_pixels=(1.0, 8), defect_warm_clusters=(0.5, 5), defect_warm_rate_e_per_s=40.0,
                    defect_hot_columns=1, defect_hot_column_adu=40.0, defect_cold_columns=0,
                    defect_trail_fraction=0.1, defect_trails_per_frame=1, defect_trail_e_per_px=1500.0,
                    defect_cosmics_per_frame=18.0, defect_full_well_e=0.0, defect_blooming=False,
                    defect_vignetting=0.08, defect_glow_e_per_s=15.0, defect_bias_jitter_adu=2.0),
    "harsh": dict(defect_hot_pixels=(100.0, 1100), defect_hot_rate_e_per_s=500.0, defect_fixed_pixels=(30.0, 300),
                  defect_saturated_pixels=(10.0, 120), defect_warm_clusters=(3.0, 30), defect_warm_rate_e_per_s=150.0,
                  defect_hot_columns=3, defect_hot_column_adu=150.0, defect_cold_columns=1,
                  defect_trail_fraction=0.25, defect_trails_per_frame=2, defect_trail_e_per_px=3000.0,
                  defect_cosmics_per_frame=60.0, defect_full_well_e=8000.0, defect_blooming=True,
                  defect_vignetting=0.25, defect_glow_e_per_s=150.0, defect_bias_jitter_adu=8.0),
}
#: the SimConfig fields a defect preset sets (None in the config: take the preset's value)
DEFECT_FIELDS = tuple(DEFECT_PRESETS["none"])


@dataclass
class SimConfig:
    """Every parameter of a simulated session (units in the names).

    Defaults: the papers' instrument (KAF-16803, 4096 × 4096 px of 9 µm, f = 600 mm) at the
    papers' station; :meth:`preset` gives ``"small"`` (1024 × 1024 px of 36 µm, same field)
    for fast tests.  Angles of the instrument are small arcsec/arcmin numbers; the azimuth zero
    is the position angle (north through east) of the sky direction of image +y at θ = 0.
    """

    # --- site (geodetic, GNSS) and the deflection of the vertical
    lat_deg: float = 34.316
    lon_deg: float = 109.121
    height_m: float = 400.0
    xi_arcsec: float = 3.0
    eta_arcsec: float = -4.0
    # --- session
    start_utc: str = "2025-10-15T14:00:00.000"
    n_frames: int | None = None  # None: one pass of the scheme (16 for cycle16)
    scheme: str = "cycle16"  # cycle16 | cycle8 | pairs | list
    rotation_angles_deg: tuple[float, ...] | None = None  # the list for scheme "list"
    rotation_offset_deg: float = 0.0  # true turn of the scheme's 0°
    exptime_s: float = 1.0
    interval_s: float = 20.0  # start to start
    # --- sensor and optics
    nx: int = 4096
    ny: int = 4096
    pixel_size_x_um: float = 9.0
    pixel_size_y_um: float = 9.0
    focal_length_mm: float = 600.0
    aperture_mm: float = 100.0
    obstruction: float = 0.0  # central obstruction, fraction of the diameter
    # --- instrument geometry
    axis_tilt_east_arcsec: float = 4.0  # rotation axis A − plumb line U, along E
    axis_tilt_north_arcsec: float = -2.5  # ... along N
    axis_wobble_arcsec: float = 0.3  # per frame, per component (the tiltmeter sees it)
    optical_offset_x_arcmin: float = 3.0  # optical axis − rotation axis, instrument x
    optical_offset_y_arcmin: float = -2.0  # ... instrument y
    principal_offset_x_px: float = 12.5  # principal point − sensor centre
    principal_offset_y_px: float = -7.25
    azimuth_zero_deg: float = 23.0  # position angle of image +y at θ = 0
    parity: int = 1  # +1: sky as seen from below; −1: mirrored
    distortion_corner_px: float = 0.3  # radial distortion at the sensor corner (+ = outward)
    # decentering (tangential, Brown-Conrady) distortion fixed to the sensor, dimensionless, per tan²
    # of the field angle like k1: X' = X(1 + k1 r²) + 2 p1 X Y + p2 (r² + 2X²),
    # Y' = Y(1 + k1 r²) + p1 (r² + 2Y²) + 2 p2 X Y (see decentering_corner_px)
    distortion_p1: float = 0.0
    distortion_p2: float = 0.0
    rotation_error_arcsec: float = 20.0  # positioning scatter of the true turn
    encoder_noise_arcsec: float = 1.0  # ROTATANG − true turn
    # encoder eccentricity: ROTATANG = θ + e·sin(θ − φ) + noise (e in arcsec, φ in deg, θ the true turn)
    encoder_eccentricity_arcsec: float = 0.0
    encoder_eccentricity_phase_deg: float = 0.0
    tilt_zero_x_arcsec: float = 1.5  # tiltmeter zero offsets (turn with the instrument)
    tilt_zero_y_arcsec: float = -0.8
    tilt_noise_arcsec: float = 0.05
    # tiltmeter calibration: with t = (tx, ty) the axis tilt A − U along image +x, +y and
    # R(α) = [[cos α, sin α], [−sin α, cos α]] (the meter's axes turned by α from image +x toward +y),
    # TILTX, TILTY = diag(tilt_scale_x, tilt_scale_y)·R(α)·t + tilt_zero_x/y_arcsec + noise
    tilt_scale_x: float = 1.0
    tilt_scale_y: float = 1.0
    tilt_axes_angle_deg: float = 0.0  # α
    # --- atmosphere
    pressure_hpa: float | None = None  # None: standard atmosphere at height_m
    temperature_c: float = 10.0
    humidity_pct: float = 50.0
    wavelength_um: float = 0.6
    image_motion_arcsec: float = 0.25  # rms per image axis, random per frame
    # wind-driven image motion fixed on the sky: rms of the whole-frame displacement along local
    # east / north (arcsec); when either is set (the other: image_motion_arcsec) the motion is
    # drawn on the sky and converted to pixels through each frame's pose (None, None: per image axis)
    image_motion_east_arcsec: float | None = None
    image_motion_north_arcsec: float | None = None
    # --- clock
    timing_jitter_s: float = 0.0  # rms error of each frame's recorded DATE-OBS (stars: the true epoch)
    clock_offset_s: float = 0.0  # constant clock error: DATE-OBS = true start + clock_offset_s + jitter
    # --- PSF
    psf: str = "gaussian"  # gaussian | moffat
    psf_fwhm_arcsec: float = 8.0
    moffat_beta: float = 3.0
    defocus_arcsec: float = 0.0  # diameter of the defocused pupil image (uniform disk)
    # --- photometry and stars
    zero_point_e_per_s_m2: float = 1.0e10  # electrons/s/m² of a G = 0 star (all throughput)
    sky_mag_arcsec2: float = 20.5
    sky_gradient: float = 0.1  # fractional change of the sky across the sensor
    sky_gradient_angle_deg: float = 30.0  # direction of increase, from image +x to +y
    dark_e_per_s: float = 0.02
    catalog: str | None = None  # None: the default store; a path; or "synthetic"
    catalog_mag_max: float | None = None  # use catalogue stars to this G (None: all)
    faint_mag_max: float = 14.0  # non-catalogue stars from the catalogue limit to this G
    faint_slope: float = 0.35  # d log10 N / dG of the faint star counts
    # --- detector
    gain_e_per_adu: float = 1.5
    read_noise_e: float = 9.0
    bias_adu: float = 1000.0
    full_well_e: float = 100000.0
    adc_max: int = 65535
    hot_pixel_fraction: float = 2e-5
    hot_pixel_rate_e_per_s: float = 300.0  # median dark rate of a hot pixel
    cosmic_rate_per_cm2_s: float = 0.02
    # --- detector defects (docs/simulate.md): a preset, and its values (None: the preset's)
    defects: str = "none"  # none | typical | harsh
    defect_hot_pixels: int | None = None  # extra dark-rate hot pixels (count)
    defect_hot_rate_e_per_s: float | None = None  # their median dark rate (lognormal, sigma 1)
    defect_fixed_pixels: int | None = None  # hot pixels stuck at a constant level below the ADC ceiling
    defect_fixed_level_min_adu: float = 52000.0  # ... level drawn uniformly (integer ADU) in [min, max]
    defect_fixed_level_max_adu: float = 60000.0
    defect_saturated_pixels: int | None = None  # pixels stuck at adc_max
    defect_warm_clusters: int | None = None  # 2 x 2 / 3 x 3 groups of warm pixels
    defect_warm_rate_e_per_s: float | None = None  # their dark rate (per pixel, x U(0.5, 1.5))
    defect_hot_columns: int | None = None  # columns with a constant ADU offset (whole or partial)
    defect_hot_column_adu: float | None = None  # the offset (per column x U(0.5, 1.5))
    defect_cold_columns: int | None = None  # columns of reduced response
    defect_cold_column_factor: float = 0.3  # ... the fraction of the signal above bias they keep
    defect_trail_fraction: float | None = None  # fraction of the frames crossed by satellite/aircraft trails
    defect_trails_per_frame: int | None = None  # trails on such a frame
    defect_trail_e_per_px: float | None = None  # median trail brightness (e- per px of length, lognormal 0.5)
    defect_cosmics_per_frame: float | None = None  # extra cosmic-ray tracks per frame (Poisson mean)
    defect_full_well_e: float | None = None  # full well of the defect sensor (0: full_well_e)
    defect_blooming: bool | None = None  # no anti-blooming: charge above the full well bleeds along the column
    defect_vignetting: float | None = None  # fractional fall-off (sky and stars) at the sensor corner, quadratic in r
    defect_glow_e_per_s: float | None = None  # amplifier glow at its corner (e-/s per px)
    defect_glow_length: float = 0.1  # ... e-folding length, fraction of the sensor width
    defect_bias_jitter_adu: float | None = None  # rms of the random bias offset per frame (integer ADU)
    # --- clouds (0-based frame indices)
    clouds: tuple[int, ...] = ()
    cloud_transmission: float = 0.0  # 0 opaque; e.g. 0.3 thin
    cloud_edge_px: float | None = None  # soft-edge width; None: 3 % of the sensor width
    cloud_cover: float | None = None  # fraction of the sensor under the cloud; None: about half (random edge)
    # --- output
    noise_free: bool = False
    dtype: str = "uint16"  # uint16 (BZERO = 32768) | float32
    seed: int = 1

    # ------------------------------------------------------------------ construction
    @classmethod
    def preset(cls, name: str = "kaf16803", **overrides) -> "SimConfig":
        """A configuration from a sensor preset (``"small"`` or ``"kaf16803"``) + overrides."""
        if name not in PRESETS:
            raise DzcError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
        names = {f.name for f in fields(cls)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise DzcError(f"unknown simulation parameter {bad[0]!r}")
        cfg = cls(**{**PRESETS[name], **overrides})
        cfg.check()
        return cfg

    def replace(self, **changes) -> "SimConfig":
        cfg = replace(self, **changes)
        cfg.check()
        return cfg

    def to_dict(self) -> dict:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    # ------------------------------------------------------------------ defects
    def defect_params(self) -> dict[str, Any]:
        """The defect parameters in force: the preset's (counts scaled with the sensor's
        pixel count), overridden by every field that is not None."""
        if self.defects not in DEFECT_PRESETS:
            raise DzcError(f"simulation option defects = {self.defects!r}: choose from {', '.join(DEFECT_PRESETS)}")
        mpx = self.nx * self.ny / 1e6
        out: dict[str, Any] = {}
        for name, v in DEFECT_PRESETS[self.defects].items():
            own = getattr(self, name)
            if own is not None:
                v = own
            elif isinstance(v, tuple):
                v = int(round(max(v[1], v[0] * mpx)))
            out[name] = v
        for name in ("defect_fixed_level_min_adu", "defect_fixed_level_max_adu", "defect_cold_column_factor",
                     "defect_glow_length"):
            out[name] = getattr(self, name)
        return out

    @property
    def defects_active(self) -> bool:
        """Whether any defect is rendered (False: exactly the defect-free renderer)."""
        p = self.defect_params()
        return any([
            p["defect_hot_pixels"] > 0 and p["defect_hot_rate_e_per_s"] > 0,
            p["defect_fixed_pixels"] > 0, p["defect_saturated_pixels"] > 0,
            p["defect_warm_clusters"] > 0 and p["defect_warm_rate_e_per_s"] > 0,
            p["defect_hot_columns"] > 0 and p["defect_hot_column_adu"] > 0, p["defect_cold_columns"] > 0,
            p["defect_trail_fraction"] > 0 and p["defect_trails_per_frame"] > 0 and p["defect_trail_e_per_px"] > 0,
            p["defect_cosmics_per_frame"] > 0, 0 < p["defect_full_well_e"] < self.full_well_e,
            bool(p["defect_blooming"]), p["defect_vignetting"] > 0, p["defect_glow_e_per_s"] > 0,
            p["defect_bias_jitter_adu"] > 0])

    # ------------------------------------------------------------------ derived values
    @property
    def plumb_line_deg(self) -> tuple[float, float]:
        return plumb_line_deg(self.lat_deg, self.lon_deg, self.xi_arcsec, self.eta_arcsec)

    @property
    def pixel_scale_x_arcsec(self) -> float:
        return math.degrees(math.atan(self.pixel_size_x_um * 1e-3 / self.focal_length_mm)) * 3600.0

    @property
    def pixel_scale_y_arcsec(self) -> float:
        return math.degrees(math.atan(self.pixel_size_y_um * 1e-3 / self.focal_length_mm)) * 3600.0

    @property
    def fwhm_px(self) -> float:
        return self.psf_fwhm_arcsec / math.sqrt(self.pixel_scale_x_arcsec * self.pixel_scale_y_arcsec)

    @property
    def pressure_used_hpa(self) -> float:
        if self.pressure_hpa is not None:
            return float(self.pressure_hpa)
        return standard_pressure_hpa(self.height_m)

    @property
    def collecting_area_m2(self) -> float:
        r = self.aperture_mm * 1e-3 / 2.0
        return math.pi * r * r * (1.0 - self.obstruction ** 2)

    @property
    def k1(self) -> float:
        """Radial distortion coefficient (per tan² of the field angle): x' = x·(1 + k1·r²)."""
        rc = math.hypot(self.nx * self.pixel_size_x_um, self.ny * self.pixel_size_y_um) / 2e3 / self.focal_length_mm
        return self.distortion_corner_px / (rc ** 3 * self.focal_length_mm * 1e3 / self.pixel_size_x_um)

    @property
    def decentering_corner_px(self) -> float:
        """For orientation: the largest displacement (px) that the decentering distortion
        (``distortion_p1``, ``distortion_p2``) gives at one of the four sensor corners, taken about
        the sensor centre as for :attr:`k1`: max |(f_x·ΔX, f_y·ΔY)| with ΔX, ΔY from
        :func:`decentering` at X = ±nx·p_x / 2f, Y = ±ny·p_y / 2f.  On the kaf16803 preset
        (corner at tan 0.0307 along each axis, f = 66 667 px) p1 = 2e-5 gives 0.0056 px and
        p1 = 1e-3 gives 0.28 px (|Δ| = √5·|p1|·r² at a corner of a square sensor)."""
        a = self.nx * self.pixel_size_x_um / 2e3 / self.focal_length_mm
        b = self.ny * self.pixel_size_y_um / 2e3 / self.focal_length_mm
        fx = self.focal_length_mm * 1e3 / self.pixel_size_x_um
        fy = self.focal_length_mm * 1e3 / self.pixel_size_y_um
        best = 0.0
        for X, Y in ((a, b), (-a, b), (a, -b), (-a, -b)):
            dX, dY = decentering(X, Y, self.distortion_p1, self.distortion_p2)
            best = max(best, math.hypot(fx * dX, fy * dY))
        return best

    def tilt_meter_arcsec(self, tx_arcsec, ty_arcsec) -> tuple[float, float]:
        """The tiltmeter's calibrated response (arcsec) to the axis tilt (tx, ty) along image
        +x, +y (arcsec), without zero offsets and noise: diag(tilt_scale_x, tilt_scale_y)·R(α)·(tx, ty)
        with α = ``tilt_axes_angle_deg`` and R(α) = [[cos α, sin α], [−sin α, cos α]] (the meter's
        x axis is cos α·ux + sin α·uy, its y axis −sin α·ux + cos α·uy).  Defaults: (tx, ty) exactly."""
        a = math.radians(self.tilt_axes_angle_deg)
        c, s = math.cos(a), math.sin(a)
        return self.tilt_scale_x * (c * tx_arcsec + s * ty_arcsec), self.tilt_scale_y * (-s * tx_arcsec + c * ty_arcsec)

    def encoder_eccentricity_deg(self, theta_deg):
        """The encoder's eccentricity error (deg) at the true turn ``theta_deg`` (deg):
        e·sin(θ − φ), e = ``encoder_eccentricity_arcsec`` / 3600, φ = ``encoder_eccentricity_phase_deg``
        (ROTATANG = θ + this + encoder noise).  Zero (±0.0) with the default e = 0."""
        th = np.asarray(theta_deg, float)
        return self.encoder_eccentricity_arcsec / 3600.0 * np.sin(np.radians(th - self.encoder_eccentricity_phase_deg))

    def angles_deg(self) -> np.ndarray:
        """The nominal turn of each frame (deg, before positioning error)."""
        return rotation_angles_deg(self.scheme, self.n_frames, self.rotation_angles_deg) + self.rotation_offset_deg

    # ------------------------------------------------------------------ validation
    def check(self) -> None:
        """Raise :class:`DzcError` (one line naming the option) for an impossible value."""
        def bad(name, why):
            raise DzcError(f"simulation option {name} = {getattr(self, name)!r}: {why}")

        if not -89.0 <= self.lat_deg <= 89.0:
            bad("lat_deg", "latitude must be within [-89, 89] deg")
        if not -180.0 <= self.lon_deg <= 360.0:
            bad("lon_deg", "longitude must be within [-180, 360] deg")
        if not -500.0 <= self.height_m <= 9000.0:
            bad("height_m", "height must be within [-500, 9000] m")
        for name in ("xi_arcsec", "eta_arcsec"):
            if not abs(getattr(self, name)) <= 300.0:
                bad(name, "deflection must be within ±300 arcsec")
        if self.scheme not in SCHEMES:
            bad("scheme", f"unknown rotation scheme (choose from {', '.join(SCHEMES)})")
        if self.scheme == "list" and not self.rotation_angles_deg:
            bad("rotation_angles_deg", "scheme 'list' needs a list of angles")
        if self.n_frames is not None and not 1 <= int(self.n_frames) <= 100000:
            bad("n_frames", "must be at least 1")
        if not 0.0 <= self.exptime_s <= 3600.0:
            bad("exptime_s", "exposure must be within [0, 3600] s")
        if self.interval_s < self.exptime_s or self.interval_s < 0.001:
            bad("interval_s", "the interval (start to start) must be at least 1 ms (DATE-OBS has ms precision) "
                              "and at least the exposure time")
        for name in ("nx", "ny"):
            if not 16 <= int(getattr(self, name)) <= 20000:
                bad(name, "sensor size must be 16 … 20000 px")
        for name in ("pixel_size_x_um", "pixel_size_y_um", "focal_length_mm", "aperture_mm",
                     "psf_fwhm_arcsec", "gain_e_per_adu", "full_well_e"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, "must be a positive number")
        if self.fwhm_px < 0.5:
            bad("psf_fwhm_arcsec", f"PSF FWHM is {self.fwhm_px:.2f} px; at least 0.5 px needed")
        if self.psf not in ("gaussian", "moffat"):
            bad("psf", "choose gaussian or moffat")
        if self.psf == "moffat" and not self.moffat_beta > 1.0:
            bad("moffat_beta", "must be > 1")
        if self.parity not in (1, -1):
            bad("parity", "must be +1 or -1")
        for name in ("read_noise_e", "dark_e_per_s", "hot_pixel_fraction", "cosmic_rate_per_cm2_s",
                     "image_motion_arcsec", "encoder_noise_arcsec", "tilt_noise_arcsec",
                     "rotation_error_arcsec", "axis_wobble_arcsec", "defocus_arcsec", "bias_adu",
                     "zero_point_e_per_s_m2", "humidity_pct"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                bad(name, "must be a non-negative number")
        for name in ("image_motion_east_arcsec", "image_motion_north_arcsec"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                bad(name, "must be a non-negative number (arcsec) or None")
        if not (isinstance(self.timing_jitter_s, (int, float)) and math.isfinite(self.timing_jitter_s)
                and 0.0 <= self.timing_jitter_s <= 10.0):
            bad("timing_jitter_s", "the rms timing error must be within [0, 10] s")
        self._check_instrument(bad)
        self._check_environment(bad)
        if self.dtype not in ("uint16", "float32"):
            bad("dtype", "choose uint16 or float32")
        if not 1 <= self.adc_max <= 65535:
            bad("adc_max", "must be within [1, 65535]")
        if self.bias_adu >= self.adc_max:
            bad("bias_adu", "must be below adc_max")
        n = len(self.angles_deg())
        for c in self.clouds:
            if not 0 <= int(c) < n:
                bad("clouds", f"frame index {c} is not among the {n} frames (0-based)")
        self._check_defects(bad)
        if self.faint_mag_max > 22:
            bad("faint_mag_max", "at most G = 22")
        try:
            from astropy.time import Time

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # erfa "dubious year": the IERS check says more
                Time(self.start_utc, scale="utc")
        except Exception:
            bad("start_utc", "not an ISO 8601 UTC epoch (YYYY-MM-DDThh:mm:ss)")


    def _check_environment(self, bad) -> None:
        """Atmosphere, optics obstruction, clouds, sky (ranges)."""
        if self.humidity_pct > 100:
            bad("humidity_pct", "must be within [0, 100] %")
        if not 0.0 <= self.obstruction < 1.0:
            bad("obstruction", "must be within [0, 1)")
        if not 0.0 <= self.cloud_transmission <= 1.0:
            bad("cloud_transmission", "must be within [0, 1]")
        if self.cloud_cover is not None and not 0.0 < self.cloud_cover < 1.0:
            bad("cloud_cover", "must be within (0, 1)")
        if self.pressure_hpa is not None and not 0 <= self.pressure_hpa <= 1100:
            bad("pressure_hpa", "must be within [0, 1100] hPa")
        if not -80 <= self.temperature_c <= 60:
            bad("temperature_c", "must be within [-80, 60] °C")
        if not 0.3 <= self.wavelength_um <= 2.0:
            bad("wavelength_um", "must be within [0.3, 2] µm")
        if not abs(self.sky_gradient) < 2.0:
            bad("sky_gradient", "must be within (-2, 2)")

    def _check_instrument(self, bad) -> None:
        """The instrument defects: tiltmeter calibration, encoder eccentricity, decentering, clock offset."""
        def number(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        for name in ("tilt_scale_x", "tilt_scale_y"):
            if not (number(getattr(self, name)) and getattr(self, name) > 0):
                bad(name, "the tiltmeter scale must be a positive number (1: calibrated)")
        for name in ("tilt_axes_angle_deg", "encoder_eccentricity_arcsec", "encoder_eccentricity_phase_deg"):
            if not number(getattr(self, name)):
                bad(name, "must be a finite number")
        for name in ("distortion_p1", "distortion_p2"):
            if not (number(getattr(self, name)) and abs(getattr(self, name)) <= 0.01):
                bad(name, "the decentering coefficient must be a number within ±0.01 (typical: 1e-5 … 1e-3)")
        if not (number(self.clock_offset_s) and abs(self.clock_offset_s) <= 3600.0):
            bad("clock_offset_s", "the clock offset must be a number within ±3600 s")

    def _check_defects(self, bad) -> None:
        if self.defects not in DEFECT_PRESETS:
            bad("defects", f"unknown defect preset (choose from {', '.join(DEFECT_PRESETS)})")
        for name in DEFECT_FIELDS:
            v = getattr(self, name)
            if v is None or name == "defect_blooming":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                bad(name, "must be a non-negative number")
            if name in ("defect_hot_pixels", "defect_fixed_pixels", "defect_saturated_pixels", "defect_warm_clusters",
                        "defect_hot_columns", "defect_cold_columns", "defect_trails_per_frame") and int(v) != v:
                bad(name, "must be a whole number")
        if self.defect_blooming is not None and not isinstance(self.defect_blooming, bool):
            bad("defect_blooming", "must be true or false")
        if self.defect_trail_fraction is not None and self.defect_trail_fraction > 1:
            bad("defect_trail_fraction", "must be within [0, 1]")
        if self.defect_vignetting is not None and self.defect_vignetting >= 1:
            bad("defect_vignetting", "must be within [0, 1)")
        if not 0.0 <= self.defect_cold_column_factor <= 1.0:
            bad("defect_cold_column_factor", "must be within [0, 1]")
        if not (math.isfinite(self.defect_glow_length) and self.defect_glow_length > 0):
            bad("defect_glow_length", "must be a positive number")
        if not self.bias_adu < self.defect_fixed_level_min_adu <= self.defect_fixed_level_max_adu <= self.adc_max:
            bad("defect_fixed_level_min_adu", "need bias_adu < defect_fixed_level_min_adu <= "
                                              "defect_fixed_level_max_adu <= adc_max")
        p = self.defect_params()
        npx = int(self.nx) * int(self.ny)
        if p["defect_hot_pixels"] + p["defect_fixed_pixels"] + p["defect_saturated_pixels"] > npx // 4:
            bad("defect_hot_pixels", "hot, fixed and saturated pixels together exceed a quarter of the sensor")
        if p["defect_hot_columns"] + p["defect_cold_columns"] > int(self.nx) // 4:
            bad("defect_hot_columns", "hot and cold columns together exceed a quarter of the columns")
        if self.noise_free and self.defects_active:
            bad("defects", "detector defects are not rendered in noise-free mode (use defects none)")


def standard_pressure_hpa(height_m: float) -> float:
    """Pressure of the standard atmosphere (ISO 2533 troposphere) at ``height_m`` (hPa)."""
    return 1013.25 * (1.0 - 2.25577e-5 * height_m) ** 5.25588


def rotation_angles_deg(scheme: str = "cycle16", n_frames: int | None = None,
                        angles_deg: Sequence[float] | None = None) -> np.ndarray:
    """Nominal turn θ (deg, clockwise from above) of each frame.

    ``cycle16`` (the papers'): 0, 45, …, 315 turning clockwise, then 315, 270, …, 0 back;
    ``cycle8``: 0, 45, …, 315 once; ``pairs``: 0, 180, 0, 180, …; ``list``: ``angles_deg``.
    The pattern repeats to ``n_frames`` (default: one pass)."""
    if scheme == "list" or (angles_deg and scheme not in SCHEMES[:3]):
        base = [float(a) for a in (angles_deg or [])]
    elif scheme == "cycle16":
        base = [45.0 * i for i in range(8)] + [45.0 * (7 - i) for i in range(8)]
    elif scheme == "cycle8":
        base = [45.0 * i for i in range(8)]
    elif scheme == "pairs":
        base = [0.0, 180.0]
    else:
        raise DzcError(f"unknown rotation scheme {scheme!r} (choose from {', '.join(SCHEMES)})")
    if not base:
        raise DzcError("rotation scheme 'list' needs at least one angle")
    n = len(base) if n_frames is None else int(n_frames)
    return np.array([base[i % len(base)] for i in range(n)], dtype=float)


# --------------------------------------------------------------------------- geometry

def plumb_line_deg(lat_deg, lon_deg, xi_arcsec, eta_arcsec) -> tuple[float, float]:
    """Astronomical (Φ, Λ) in deg: Φ = φ + ξ, Λ = λ + η / cos φ."""
    phi = lat_deg + xi_arcsec / 3600.0
    lam = lon_deg + eta_arcsec / 3600.0 / math.cos(math.radians(lat_deg))
    return phi, lam


def local_frame(lat_deg: float, lon_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E, N, U) ITRS unit vectors at (lat, lon): U = (cosΦ cosΛ, cosΦ sinΛ, sinΦ),
    E = (−sinΛ, cosΛ, 0), N = U × E (docs/architecture.md)."""
    p, l = math.radians(lat_deg), math.radians(lon_deg)
    U = np.array([math.cos(p) * math.cos(l), math.cos(p) * math.sin(l), math.sin(p)])
    E = np.array([-math.sin(l), math.cos(l), 0.0])
    N = np.cross(U, E)
    return E, N, U


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _min_rotation(a, b) -> Rotation:
    """The smallest rotation taking unit vector a to unit vector b."""
    c = np.cross(a, b)
    s = np.linalg.norm(c)
    if s < 1e-300:
        return Rotation.identity()
    ang = math.atan2(s, float(np.dot(a, b)))
    return Rotation.from_rotvec(c / s * ang)


def decentering(X, Y, p1: float, p2: float):
    """Brown–Conrady decentering (tangential) distortion of the gnomonic coordinates X, Y
    (tangents of the field angle about the optical axis, dimensionless; arrays broadcast):
    (ΔX, ΔY) = (2·p1·X·Y + p2·(r² + 2X²), p1·(r² + 2Y²) + 2·p2·X·Y), r² = X² + Y²,
    to be added to the radially distorted X·(1 + k1·r²), Y·(1 + k1·r²)."""
    r2 = X * X + Y * Y
    xy2 = 2.0 * X * Y
    return p1 * xy2 + p2 * (r2 + 2.0 * X * X), p1 * (r2 + 2.0 * Y * Y) + p2 * xy2


@dataclass
class CameraPose:
    """The camera of one frame: ITRS unit vectors of the optical axis and of the sky directions
    of image +x and +y (at the optical axis), the rotation axis, the principal point (px,
    origin 0), the focal length in pixels along x and y, the radial distortion k1 and the
    decentering distortion p1, p2 (dimensionless, fixed to the sensor; :func:`decentering`)."""

    optical: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    axis: np.ndarray
    pp_x_px: float
    pp_y_px: float
    f_x_px: float
    f_y_px: float
    k1: float
    p1: float = 0.0
    p2: float = 0.0

    def project(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (x, y), origin 0, of ITRS directions ``s`` (..., 3): gnomonic about the optical
        axis, X = s·ux / s·O, Y = s·uy / s·O, then X' = X·(1 + k1·r²) + ΔX, Y' = Y·(1 + k1·r²) + ΔY
        (:func:`decentering`; r² = X² + Y²), x = x_pp + f_x·X', y = y_pp + f_y·Y'.  Every star,
        axis, zenith and image-motion pixel of the simulator goes through here."""
        s = np.asarray(s, float)
        d = s @ self.optical
        X = (s @ self.ux) / d
        Y = (s @ self.uy) / d
        fac = 1.0 + self.k1 * (X * X + Y * Y)
        x, y = self.pp_x_px + self.f_x_px * X * fac, self.pp_y_px + self.f_y_px * Y * fac
        if self.p1 != 0.0 or self.p2 != 0.0:  # (without: exactly the projection before decentering)
            dX, dY = decentering(X, Y, self.p1, self.p2)
            x, y = x + self.f_x_px * dX, y + self.f_y_px * dY
        return x, y


def camera_poses(cfg: SimConfig, E, N, U, theta_deg, wobble_rad) -> tuple[list[CameraPose], np.ndarray]:
    """Poses of all frames and the nominal rotation axis A0.

    At θ = 0: A0 = U + tilt; Y_A = the direction at position angle ``azimuth_zero_deg`` (north
    through east) perpendicular to A0; X_A = parity·(A0 × Y_A) (parity +1: +x = west when
    +y = north, the sky seen from below); O0 = A0 + offsets along X_A, Y_A; the sensor axes are
    Y_A, X_A made perpendicular to O0.  Frame i: the camera turned about A0 by −θ_i (right-handed,
    i.e. clockwise from above), then the whole instrument tilted by the wobble (the smallest
    rotation taking A0 to A_i)."""
    A0 = _unit(U + cfg.axis_tilt_east_arcsec * ARCSEC * E + cfg.axis_tilt_north_arcsec * ARCSEC * N)
    Np = _unit(N - np.dot(N, A0) * A0)
    Ep = np.cross(Np, A0)
    psi = math.radians(cfg.azimuth_zero_deg)
    Y_A = math.cos(psi) * Np + math.sin(psi) * Ep
    X_A = cfg.parity * np.cross(A0, Y_A)
    O0 = _unit(A0 + cfg.optical_offset_x_arcmin * ARCMIN * X_A + cfg.optical_offset_y_arcmin * ARCMIN * Y_A)
    uy0 = _unit(Y_A - np.dot(Y_A, O0) * O0)
    ux0 = cfg.parity * np.cross(O0, uy0)
    ppx = (cfg.nx - 1) / 2.0 + cfg.principal_offset_x_px
    ppy = (cfg.ny - 1) / 2.0 + cfg.principal_offset_y_px
    fx = cfg.focal_length_mm * 1e3 / cfg.pixel_size_x_um
    fy = cfg.focal_length_mm * 1e3 / cfg.pixel_size_y_um
    poses = []
    for th, (we, wn) in zip(theta_deg, wobble_rad):
        A = _unit(A0 + we * E + wn * N)
        R = _min_rotation(A0, A) * Rotation.from_rotvec(-math.radians(th) * A0)
        o, x, y = R.apply(np.stack([O0, ux0, uy0]))
        poses.append(CameraPose(optical=o, ux=x, uy=y, axis=A, pp_x_px=ppx, pp_y_px=ppy,
                                f_x_px=fx, f_y_px=fy, k1=cfg.k1, p1=cfg.distortion_p1, p2=cfg.distortion_p2))
    return poses, A0


# --------------------------------------------------------------------------- stars

def _catalog_dtype():
    try:
        from .catalog import CATALOG_DTYPE

        return CATALOG_DTYPE
    except Exception:  # pragma: no cover - catalogue module absent
        return np.dtype([("catalog_id", "<i8"), ("ra_deg", "<f8"), ("dec_deg", "<f8"),
                         ("ref_epoch_jyear", "<f8"), ("pmra_masyr", "<f4"), ("pmdec_masyr", "<f4"),
                         ("parallax_mas", "<f4"), ("mag", "<f4")])


def _random_cap(rng, n, ra_deg, dec_deg, radius_deg):
    """``n`` directions uniform on the spherical cap (ICRS deg)."""
    cr = math.cos(math.radians(radius_deg))
    z = rng.uniform(cr, 1.0, n)
    ph = rng.uniform(0, 2 * math.pi, n)
    r = np.sqrt(1 - z * z)
    v = np.stack([r * np.cos(ph), r * np.sin(ph), z], axis=1)  # about +z
    a, d = math.radians(ra_deg), math.radians(dec_deg)
    c = np.array([math.cos(d) * math.cos(a), math.cos(d) * math.sin(a), math.sin(d)])
    e = np.array([-math.sin(a), math.cos(a), 0.0])
    nn = np.cross(c, e)
    w = v[:, 0:1] * e + v[:, 1:2] * nn + v[:, 2:3] * c
    return np.degrees(np.arctan2(w[:, 1], w[:, 0])) % 360.0, np.degrees(np.arcsin(np.clip(w[:, 2], -1, 1)))


def _random_mags(rng, n, g_lo, g_hi, slope):
    """G magnitudes in (g_lo, g_hi] with dN/dG ∝ 10^(slope·G)."""
    v = rng.random(n)
    return g_lo + np.log10(1.0 + v * (10.0 ** (slope * (g_hi - g_lo)) - 1.0)) / slope


def synthetic_catalog(ra_deg: float, dec_deg: float, radius_deg: float, *, mag_max: float = 10.0,
                      density_per_deg2: float = 7.0, seed: int = 0) -> np.ndarray:
    """A random catalogue (``CATALOG_DTYPE``) in a cone: ``density_per_deg2`` stars brighter
    than G = 10 per deg² (the sky average), counts ∝ 10^(0.35 G) from G = 3 to ``mag_max``,
    Gaia-like proper motions and parallaxes, reference epoch J2016.0, ids 10^15 + k.
    Deterministic for given arguments.  For tests and demos without the catalogue store."""
    rng = np.random.default_rng([int(seed), 7001])
    area = 2 * math.pi * (1 - math.cos(math.radians(radius_deg))) * (180 / math.pi) ** 2
    n_mean = density_per_deg2 * area * (10 ** (0.35 * (mag_max - 10.0)) - 10 ** (0.35 * (3.0 - 10.0)))
    n = int(rng.poisson(max(n_mean, 0.0)))
    out = np.zeros(n, dtype=_catalog_dtype())
    out["catalog_id"] = 10**15 + np.arange(n)
    out["ra_deg"], out["dec_deg"] = _random_cap(rng, n, ra_deg, dec_deg, radius_deg)
    out["ref_epoch_jyear"] = 2016.0
    out["pmra_masyr"] = rng.normal(0, 15, n)
    out["pmdec_masyr"] = rng.normal(0, 15, n)
    out["parallax_mas"] = rng.exponential(2.0, n)
    out["mag"] = _random_mags(rng, n, 3.0, mag_max, 0.35)
    for name in ("source_id",):
        if name in out.dtype.names:
            out[name] = out["catalog_id"]
    if "has_pm" in out.dtype.names:
        out["has_pm"] = True
    return out


def _cone_select(stars, ra_deg, dec_deg, radius_deg):
    v = _radec_to_vec(stars["ra_deg"], stars["dec_deg"])
    c = _radec_to_vec(np.array([ra_deg]), np.array([dec_deg]))[0]
    return stars[v @ c >= math.cos(math.radians(radius_deg))]


def _radec_to_vec(ra_deg, dec_deg):
    a, d = np.radians(ra_deg), np.radians(dec_deg)
    return np.stack([np.cos(d) * np.cos(a), np.cos(d) * np.sin(a), np.sin(d)], axis=-1)


# --------------------------------------------------------------------------- the simulator

def _offline_iers():
    from astropy.utils import iers

    iers.conf.auto_download = False
    iers.conf.auto_max_age = None
    return iers


class SessionSimulator:
    """Prepared simulation of one session: site, instrument poses, stars, noise tables.

    ``sim = SessionSimulator(config)``; ``data, truth = sim.render(i)`` renders frame ``i``
    (array ``data[y, x]`` and its truth record); :meth:`header` builds its FITS header;
    :meth:`run` writes the whole session.  ``catalog``: ``None`` (``config.catalog``: the
    default store, a store path or ``"synthetic"``), a :class:`dzc.catalog.Catalog`-like object
    with ``query_cone``, or a structured array of catalogue stars."""

    def __init__(self, config: SimConfig, catalog=None):
        config.check()
        self.cfg = cfg = config
        iers = _offline_iers()
        from astropy.time import Time
        import astropy.units as u

        self._u = u
        self.phi_deg, self.lam_deg = cfg.plumb_line_deg
        self.E, self.N, self.U = local_frame(self.phi_deg, self.lam_deg)
        # --- epochs (DATE-OBS has ms precision: the true epochs are whole ms; without timing
        # jitter and clock offset the written epochs are exactly the true ones)
        nominal = cfg.angles_deg()
        self.n = len(nominal)
        #: drawn clock jitter of each frame (s), its own stream ("timing"):
        #: DATE-OBS = true start + clock_offset_s + it (rounded to ms)
        self.timing_error_drawn_s = self._rng("timing").normal(0.0, cfg.timing_jitter_s, self.n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # erfa "dubious year" beyond the leap-second table
            t0 = Time(cfg.start_utc, scale="utc")
            starts = t0 + np.arange(self.n) * cfg.interval_s * u.s
            self.t_start = Time(list(starts.utc.isot), scale="utc")  # true starts (stars are rendered at these)
            self.t_mid = self.t_start + 0.5 * cfg.exptime_s * u.s
            if cfg.timing_jitter_s > 0 or cfg.clock_offset_s != 0:
                hdr = self.t_start + (cfg.clock_offset_s + self.timing_error_drawn_s) * u.s
                self.t_start_header = Time(list(hdr.utc.isot), scale="utc")  # DATE-OBS, rounded to ms
            else:
                self.t_start_header = self.t_start
            #: DATE-OBS − true start (s): clock offset + the drawn jitter, rounded to the header's ms
            self.timing_error_s = np.round((self.t_start_header - self.t_start).to_value(u.s), 6)
            self._check_eop(iers)
        # --- random parameters of the session (independent streams, reproducible per seed)
        rng = self._rng("instrument")
        self.theta_deg = nominal + rng.normal(0, cfg.rotation_error_arcsec, self.n) / 3600.0
        encoder_noise_deg = rng.normal(0, cfg.encoder_noise_arcsec, self.n) / 3600.0
        #: the encoder's eccentricity error e·sin(θ − φ) of each frame (deg; ±0 without eccentricity)
        self.encoder_eccentricity_deg = cfg.encoder_eccentricity_deg(self.theta_deg)
        self.rotatang_deg = self.theta_deg + self.encoder_eccentricity_deg + encoder_noise_deg
        self.wobble_rad = rng.normal(0, cfg.axis_wobble_arcsec, (self.n, 2)) * ARCSEC
        self.tilt_noise_arcsec = rng.normal(0, cfg.tilt_noise_arcsec, (self.n, 2))
        self.poses, self.A0 = camera_poses(cfg, self.E, self.N, self.U, self.theta_deg, self.wobble_rad)
        self.scale_x_arcsec = cfg.pixel_scale_x_arcsec
        self.scale_y_arcsec = cfg.pixel_scale_y_arcsec
        self._image_motion()
        self.clouds = {int(i): self._cloud(int(i)) for i in cfg.clouds}
        # --- geometry of the field
        self.fwhm_px = cfg.fwhm_px
        half_diag = math.atan(math.hypot(cfg.nx * cfg.pixel_size_x_um, cfg.ny * cfg.pixel_size_y_um) / 2e3 / cfg.focal_length_mm)
        pp_off = math.hypot(cfg.principal_offset_x_px * cfg.pixel_size_x_um, cfg.principal_offset_y_px * cfg.pixel_size_y_um) / 1e3 / cfg.focal_length_mm
        extra = (math.hypot(cfg.axis_tilt_east_arcsec, cfg.axis_tilt_north_arcsec) + 5 * cfg.axis_wobble_arcsec) * ARCSEC \
            + math.hypot(cfg.optical_offset_x_arcmin, cfg.optical_offset_y_arcmin) * ARCMIN + pp_off \
            + _SIDEREAL_RATE * cfg.exptime_s + (64 + cfg.defocus_arcsec / self.scale_x_arcsec) * self.scale_x_arcsec * ARCSEC
        self.frame_radius_deg = math.degrees(half_diag + extra) + 0.05
        self._zenith_icrs()
        self._load_stars(catalog)
        self._hot_pixels()
        # --- sky and noise
        sky_rate = cfg.zero_point_e_per_s_m2 * cfg.collecting_area_m2 * 10 ** (-0.4 * cfg.sky_mag_arcsec2) \
            * self.scale_x_arcsec * self.scale_y_arcsec
        self.sky_e = sky_rate * cfg.exptime_s
        g = cfg.sky_gradient * self.sky_e
        ga = math.radians(cfg.sky_gradient_angle_deg)
        bx, by = g * math.cos(ga) / cfg.nx, g * math.sin(ga) / cfg.ny
        a = self.sky_e + cfg.dark_e_per_s * cfg.exptime_s - bx * (cfg.nx - 1) / 2 - by * (cfg.ny - 1) / 2
        self.sky_plane = (a, bx, by)
        self._noise = None
        self._defect_noise = None
        #: frame → (its stars, alt, az) computed ahead by prepare_apparent, used once by render
        self._apparent_cache: dict[int, tuple] = {}
        self._setup_defects()

    # ------------------------------------------------------------------ set-up helpers
    def _rng(self, purpose: str, i: int = 0) -> np.random.Generator:
        code = sum((k + 1) * ord(ch) for k, ch in enumerate(purpose))
        return np.random.default_rng([int(self.cfg.seed) & 0xFFFFFFFF, code, int(i)])

    @property
    def image_motion_on_sky(self) -> bool:
        """Whether the image motion is drawn on the sky (east, north) rather than per image axis."""
        return self.cfg.image_motion_east_arcsec is not None or self.cfg.image_motion_north_arcsec is not None

    def sky_motion_jacobian(self, i: int, h_arcsec: float = 1.0) -> np.ndarray:
        """d(pixel x, y) / d(east, north displacement in arcsec) of frame ``i`` at the plumb line
        (2 × 2, central differences of :meth:`CameraPose.project`)."""
        p, U, E, N = self.poses[i], self.U, self.E, self.N
        cols = []
        for d in (E, N):
            xp, yp = p.project(_unit(U + h_arcsec * ARCSEC * d))
            xm, ym = p.project(_unit(U - h_arcsec * ARCSEC * d))
            cols.append([(xp - xm) / (2 * h_arcsec), (yp - ym) / (2 * h_arcsec)])
        return np.array(cols, float).T

    def _image_motion(self) -> None:
        """Per frame whole-frame image motion: ``motion_px`` (n, 2) sensor offsets, ``motion_arcsec``
        (n, 2) the same in arcsec along the image axes, ``motion_en_arcsec`` (n, 2) the displacement
        on the sky along local east and north (a star moved towards +E has x, y of its direction
        moved towards E).  Both modes draw (n, 2) normals from the "seeing" stream."""
        cfg = self.cfg
        scale = np.array([self.scale_x_arcsec, self.scale_y_arcsec])
        rng = self._rng("seeing")
        if not self.image_motion_on_sky:
            self.motion_arcsec = rng.normal(0, cfg.image_motion_arcsec, (self.n, 2))
            self.motion_px = np.stack([self.motion_arcsec[:, 0] / self.scale_x_arcsec,
                                       self.motion_arcsec[:, 1] / self.scale_y_arcsec], axis=1)
            self.motion_en_arcsec = np.array([np.linalg.solve(self.sky_motion_jacobian(i), self.motion_px[i])
                                              for i in range(self.n)]).reshape(self.n, 2)
            return
        se = cfg.image_motion_arcsec if cfg.image_motion_east_arcsec is None else cfg.image_motion_east_arcsec
        sn = cfg.image_motion_arcsec if cfg.image_motion_north_arcsec is None else cfg.image_motion_north_arcsec
        self.motion_en_arcsec = rng.normal(0, 1.0, (self.n, 2)) * np.array([se, sn], float)
        px = np.zeros((self.n, 2))
        for i, (e, nn) in enumerate(self.motion_en_arcsec):
            p = self.poses[i]
            x0, y0 = p.project(self.U)
            x1, y1 = p.project(_unit(self.U + e * ARCSEC * self.E + nn * ARCSEC * self.N))
            px[i] = (x1 - x0, y1 - y0)
        self.motion_px = px
        self.motion_arcsec = px * scale

    def _check_eop(self, iers):
        try:
            tab = iers.IERS_Auto.open()
            mjd = np.asarray(tab["MJD"].value if hasattr(tab["MJD"], "value") else tab["MJD"], float)
            ok = np.isfinite(np.asarray(tab["UT1_UTC"]).astype(float))
            lo, hi = mjd[ok].min(), mjd[ok].max()
        except Exception as exc:  # pragma: no cover - broken installation
            raise EOPError(f"cannot open the bundled IERS table ({exc})") from None
        t = self.t_mid.utc.mjd
        if t.min() < lo or t.max() > hi:
            from astropy.time import Time

            raise EOPError(f"session epochs {self.t_start[0].isot} … {self.t_mid[-1].isot} are outside the bundled IERS "
                           f"table ({Time(lo, format='mjd').iso[:10]} … {Time(hi, format='mjd').iso[:10]}); "
                           f"choose another start epoch")

    def _altaz(self, obstime, pressure=True):
        from astropy.coordinates import AltAz, EarthLocation

        u, cfg = self._u, self.cfg
        loc = EarthLocation.from_geodetic(self.lam_deg * u.deg, self.phi_deg * u.deg, cfg.height_m * u.m)
        if not pressure:
            return AltAz(obstime=obstime, location=loc)
        return AltAz(obstime=obstime, location=loc, pressure=cfg.pressure_used_hpa * u.hPa,
                     temperature=cfg.temperature_c * u.deg_C, relative_humidity=cfg.humidity_pct / 100.0,
                     obswl=cfg.wavelength_um * u.um)

    def _zenith_icrs(self):
        from astropy.coordinates import ICRS, SkyCoord

        u = self._u
        z = SkyCoord(self._altaz(self.t_mid, pressure=False).realize_frame(
            _sph(np.zeros(self.n) * u.deg, np.full(self.n, 90.0) * u.deg))).transform_to(ICRS())
        self.zenith_ra_deg = z.ra.deg
        self.zenith_dec_deg = z.dec.deg
        self.zenith_vec = _radec_to_vec(self.zenith_ra_deg, self.zenith_dec_deg)
        c = _unit(self.zenith_vec.mean(axis=0))
        self.cone_ra_deg = float(np.degrees(np.arctan2(c[1], c[0])) % 360.0)
        self.cone_dec_deg = float(np.degrees(np.arcsin(c[2])))
        spread = float(np.degrees(np.arccos(np.clip(self.zenith_vec @ c, -1, 1))).max())
        self.cone_radius_deg = spread + self.frame_radius_deg

    def _load_stars(self, catalog):
        from astropy.coordinates import SkyCoord
        from astropy.time import Time

        cfg, u = self.cfg, self._u
        ra, dec, r = self.cone_ra_deg, self.cone_dec_deg, self.cone_radius_deg
        src = catalog if catalog is not None else cfg.catalog
        if isinstance(src, np.ndarray):
            stars = _cone_select(src, ra, dec, r)
            if cfg.catalog_mag_max is not None:
                stars = stars[stars["mag"] <= cfg.catalog_mag_max]
            self.catalog_name = "array"
        elif isinstance(src, str) and src == "synthetic":
            stars = synthetic_catalog(ra, dec, r, mag_max=cfg.catalog_mag_max or 10.0, seed=cfg.seed)
            self.catalog_name = "synthetic"
        elif src is not None and hasattr(src, "query_cone"):
            stars = src.query_cone(ra, dec, r, mag_max=cfg.catalog_mag_max)
            self.catalog_name = getattr(src, "name", type(src).__name__)
        else:
            from .catalog import Catalog

            cat = Catalog.open(src)
            stars = cat.query_cone(ra, dec, r, mag_max=cfg.catalog_mag_max)
            self.catalog_name = f"{cat.name} ({cat.path})"
        for name in ("catalog_id", "ra_deg", "dec_deg", "ref_epoch_jyear", "pmra_masyr", "pmdec_masyr",
                     "parallax_mas", "mag"):
            if stars.dtype.names is None or name not in stars.dtype.names:
                raise CatalogError(f"catalogue stars lack the field {name!r}")
        n_cat = len(stars)
        self.catalog_stars = stars
        # --- the non-catalogue population, from the catalogue limit to faint_mag_max
        g_lim = cfg.catalog_mag_max if cfg.catalog_mag_max is not None else (
            math.ceil(float(np.max(stars["mag"])) * 10) / 10 if n_cat else 10.0)
        area = 2 * math.pi * (1 - math.cos(math.radians(r))) * (180 / math.pi) ** 2
        n_ref = n_cat if n_cat >= 20 else 7.0 * area * 10 ** (cfg.faint_slope * (g_lim - 10.0))
        self.catalog_limit_mag = g_lim
        rng = self._rng("faint")
        n_faint = 0
        if cfg.faint_mag_max > g_lim:
            n_faint = int(rng.poisson(n_ref * (10 ** (cfg.faint_slope * (cfg.faint_mag_max - g_lim)) - 1.0)))
        fra, fdec = _random_cap(rng, n_faint, ra, dec, r)
        fmag = _random_mags(rng, n_faint, g_lim, cfg.faint_mag_max, cfg.faint_slope)
        self.star_ra = np.concatenate([stars["ra_deg"].astype(float), fra])
        self.star_dec = np.concatenate([stars["dec_deg"].astype(float), fdec])
        self.star_mag = np.concatenate([stars["mag"].astype(float), fmag])
        self.star_id = np.concatenate([stars["catalog_id"].astype(np.int64), np.zeros(n_faint, np.int64)])
        self.star_in_cat = np.concatenate([np.ones(n_cat, bool), np.zeros(n_faint, bool)])
        pmra = np.concatenate([stars["pmra_masyr"].astype(float), np.zeros(n_faint)])
        pmdec = np.concatenate([stars["pmdec_masyr"].astype(float), np.zeros(n_faint)])
        plx = np.concatenate([stars["parallax_mas"].astype(float), np.full(n_faint, 0.5)])
        epoch = np.concatenate([stars["ref_epoch_jyear"].astype(float), np.full(n_faint, 2016.0)])
        pmra = np.nan_to_num(pmra)
        pmdec = np.nan_to_num(pmdec)
        plx = np.where(np.isfinite(plx) & (plx > 1e-3), plx, 1e-3)  # unknown/negative: 1 Mpc
        self.n_catalog_stars, self.n_faint_stars = n_cat, n_faint
        self.star_vec = _radec_to_vec(self.star_ra, self.star_dec)
        self.coords = SkyCoord(ra=self.star_ra * u.deg, dec=self.star_dec * u.deg,
                               pm_ra_cosdec=pmra * u.mas / u.yr, pm_dec=pmdec * u.mas / u.yr,
                               distance=(1000.0 / plx) * u.pc,
                               obstime=Time(epoch, format="jyear", scale="tdb"), frame="icrs")

    def _hot_pixels(self):
        cfg = self.cfg
        rng = self._rng("sensor")  # fixed on the sensor for the session
        npx = cfg.nx * cfg.ny
        n = int(rng.poisson(cfg.hot_pixel_fraction * npx))
        idx = rng.choice(npx, size=n, replace=False) if n else np.zeros(0, np.int64)
        self.hot_y, self.hot_x = np.divmod(idx, cfg.nx)
        self.hot_rate_e_per_s = cfg.hot_pixel_rate_e_per_s * rng.lognormal(0.0, 1.0, n)

    def _cloud(self, i: int) -> dict:
        """A half-frame cloud with a soft edge: transmission T(x, y) = t + (1 − t)·(1 + tanh(d/w))/2,
        d = (x − x0)·cos a + (y − y0)·sin a (px, origin 0)."""
        cfg = self.cfg
        rng = self._rng("cloud", i)
        w = cfg.cloud_edge_px if cfg.cloud_edge_px is not None else 0.03 * cfg.nx
        x0 = (cfg.nx - 1) / 2 + rng.uniform(-0.15, 0.15) * cfg.nx
        y0 = (cfg.ny - 1) / 2 + rng.uniform(-0.15, 0.15) * cfg.ny
        ang = float(rng.uniform(0, 360))
        if cfg.cloud_cover is not None:
            # put the edge so that the given fraction of the sensor lies on the cloudy side (d < 0)
            a = math.radians(ang)
            gx, gy = np.meshgrid(np.linspace(0, cfg.nx - 1, 128), np.linspace(0, cfg.ny - 1, 128))
            xc, yc = (cfg.nx - 1) / 2, (cfg.ny - 1) / 2
            d = (gx - xc) * math.cos(a) + (gy - yc) * math.sin(a)
            q = float(np.quantile(d, cfg.cloud_cover))
            x0, y0 = xc + q * math.cos(a), yc + q * math.sin(a)
        return {"kind": "opaque" if cfg.cloud_transmission == 0 else "thin",
                "transmission_min": cfg.cloud_transmission,
                "x0_px": float(x0), "y0_px": float(y0),
                "angle_deg": ang, "edge_px": float(w),
                "formula": "T = t + (1 - t) * (1 + tanh(d / edge)) / 2, d = (x - x0) cos(angle) + (y - y0) sin(angle); clear where d >> edge"}

    @staticmethod
    def cloud_transmission(cloud: dict | None, x, y):
        """Transmission of a cloud mask at pixels (x, y) (1 without cloud)."""
        if cloud is None:
            return np.ones(np.shape(x))
        a = math.radians(cloud["angle_deg"])
        d = (np.asarray(x) - cloud["x0_px"]) * math.cos(a) + (np.asarray(y) - cloud["y0_px"]) * math.sin(a)
        t = cloud["transmission_min"]
        return t + (1 - t) * 0.5 * (1 + np.tanh(d / cloud["edge_px"]))

    # ------------------------------------------------------------------ geometry per frame
    def star_directions(self, i: int, idx=None, fractions=(0.0, 0.5, 1.0)) -> np.ndarray:
        """Apparent topocentric ITRS directions (k, n, 3) of stars ``idx`` at the sub-epochs
        t_start + f·exptime (refraction about the plumb line, through astropy)."""
        u = self._u
        idx = np.arange(len(self.star_ra)) if idx is None else np.asarray(idx)
        tt = self.t_start[i] + (np.asarray(fractions, float) * self.cfg.exptime_s)[:, None] * u.s
        return self._directions(*self._apparent_altaz(idx, tt))

    def _apparent_altaz(self, idx, tt) -> tuple[np.ndarray, np.ndarray]:
        """Apparent (alt, az) in rad of stars ``idx`` at the epochs ``tt`` (a Time broadcasting
        against ``idx``, e.g. (k, 1)): astropy's apply_space_motion → AltAz, positions only.

        The moved stars carry velocities, and astropy would then also compute the velocities in
        AltAz by finite differences: four more full transforms (3/4 of the time), thrown away.
        The transform is therefore made without the velocities; astropy's position is exactly
        this (``FunctionTransformWithFiniteDifference`` transforms ``without_differentials()``
        first) but handed back through a Cartesian representation, which is repeated here so
        that alt, az are the same bits as with the velocities."""
        c = self.coords[idx]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # erfa "dubious year" on leap-second-free futures
            moved = c.apply_space_motion(new_obstime=tt).frame
            aa = moved.realize_frame(moved.data.without_differentials()).transform_to(self._altaz(tt))
            aa = aa.realize_frame(aa.data.to_cartesian())
            return aa.alt.rad, aa.az.rad

    def _directions(self, alt_rad, az_rad) -> np.ndarray:
        """ITRS unit vectors (..., 3) of apparent (alt, az): s = cos(alt)·(sin(az)·E + cos(az)·N) + sin(alt)·U."""
        ca = np.cos(alt_rad)
        return (ca * np.sin(az_rad))[..., None] * self.E + (ca * np.cos(az_rad))[..., None] * self.N \
            + np.sin(alt_rad)[..., None] * self.U

    def _frame_stars(self, i: int) -> np.ndarray:
        """Indices of the session's stars that frame ``i`` renders (within the frame radius of its zenith)."""
        return np.flatnonzero(self.star_vec @ self.zenith_vec[i] >= math.cos(math.radians(self.frame_radius_deg)))

    def _sub_fractions(self) -> tuple[float, ...]:
        """The sub-epochs (fractions of the exposure) at which the apparent places are computed."""
        return (0.0, 0.5, 1.0) if self.cfg.exptime_s > 0 else (0.0,)

    #: frames whose apparent places :meth:`run` computes in one astropy call (bounds the memory:
    #: the union of their stars × all their sub-epochs)
    APPARENT_BATCH_FRAMES = 16

    def prepare_apparent(self, frames) -> None:
        """Compute the apparent places of the stars of ``frames`` (frame indices) in one astropy
        call and keep them for :meth:`render` (each frame's entry is used once, then dropped).

        All sub-epochs of the frames (as a column) × the union of their stars (a row): astropy's
        per-epoch astrometry (precession–nutation, Earth's position) is computed once per
        epoch, its per-star work once per (epoch, star), and the per-call overhead once.  ERFA
        and astropy are elementwise, so every frame's (alt, az) are the same bits as in a call
        of its own.  (Epochs per element, i.e. only the pairs each frame needs, would repeat
        the ~1 ms per-epoch astrometry for every star.)"""
        frames = [int(i) for i in frames]
        sels = [self._frame_stars(i) for i in frames]
        uni = np.unique(np.concatenate(sels)) if sels else np.zeros(0, np.int64)
        if uni.size == 0:
            return
        u, fr = self._u, self._sub_fractions()
        k = len(fr)
        tt = (self.t_start[frames][:, None] + (np.asarray(fr, float) * self.cfg.exptime_s)[None, :] * u.s).reshape(-1, 1)
        alt, az = self._apparent_altaz(uni, tt)  # (len(frames) · k, len(uni))
        for n, (i, sel) in enumerate(zip(frames, sels)):
            cols = np.searchsorted(uni, sel)
            self._apparent_cache[i] = (sel, alt[n * k:(n + 1) * k][:, cols], az[n * k:(n + 1) * k][:, cols])

    def frame_geometry(self, i: int) -> dict:
        """Pixels (origin 0) of the rotation axis, the plumb line and the principal point in
        frame ``i``, and the tiltmeter: ``tilt_true_x/y_arcsec`` = (A − U)·ux, ·uy (image axes),
        ``tilt_meter_true_x/y_arcsec`` = the calibrated response to it
        (:meth:`SimConfig.tilt_meter_arcsec`), ``tilt_x/y_arcsec`` = that + zero + noise (TILTX/Y)."""
        p = self.poses[i]
        ax, ay = p.project(p.axis)
        zx, zy = p.project(self.U)
        d = p.axis - self.U
        tx, ty = float(d @ p.ux) / ARCSEC, float(d @ p.uy) / ARCSEC
        mx, my = self.cfg.tilt_meter_arcsec(tx, ty)
        return {"axis_x_px": float(ax), "axis_y_px": float(ay), "zenith_x_px": float(zx),
                "zenith_y_px": float(zy), "principal_x_px": p.pp_x_px, "principal_y_px": p.pp_y_px,
                "axis_tilt_east_arcsec": float(p.axis @ self.E) / ARCSEC,
                "axis_tilt_north_arcsec": float(p.axis @ self.N) / ARCSEC,
                "tilt_true_x_arcsec": tx, "tilt_true_y_arcsec": ty,
                "tilt_meter_true_x_arcsec": mx, "tilt_meter_true_y_arcsec": my,
                "tilt_x_arcsec": mx + self.cfg.tilt_zero_x_arcsec + float(self.tilt_noise_arcsec[i, 0]),
                "tilt_y_arcsec": my + self.cfg.tilt_zero_y_arcsec + float(self.tilt_noise_arcsec[i, 1])}

    # ------------------------------------------------------------------ rendering
    def _noise_model(self):
        if self._noise is None:
            cfg = self.cfg
            a, bx, by = self.sky_plane
            self._noise = sr.NoiseModel((cfg.ny, cfg.nx), a, bx, by, gain_e_per_adu=cfg.gain_e_per_adu,
                                        read_noise_e=cfg.read_noise_e, bias_adu=cfg.bias_adu,
                                        full_well_e=cfg.full_well_e, adc_max=cfg.adc_max)
        return self._noise

    def render(self, i: int) -> tuple[np.ndarray, dict]:
        """Render frame ``i``: (``data[y, x]`` in ADU, its truth record)."""
        cfg, u = self.cfg, self._u
        if not 0 <= i < self.n:
            raise DzcError(f"frame index {i} outside 0 … {self.n - 1}")
        pose = self.poses[i]
        tm = {"start": time.perf_counter()}
        # stars near this frame's zenith
        fr = self._sub_fractions()
        pre = self._apparent_cache.pop(i, None)  # from prepare_apparent
        if pre is not None:
            sel = pre[0]
            s = self._directions(pre[1], pre[2])
        else:
            sel = self._frame_stars(i)
            s = self.star_directions(i, sel, fr)
        tm["apparent"] = time.perf_counter()
        px, py = pose.project(s)  # (k, n)
        ok = (s @ pose.optical > 0).all(axis=0)
        sigma_px = self.fwhm_px / (2 * math.sqrt(2 * math.log(2)))
        if len(fr) == 3:
            trail = np.hypot(px[2] - px[0], py[2] - py[0])
            m = int(np.clip(np.ceil((trail.max() if trail.size else 0) / sigma_px) + 1, 1, 2000))
            tau = (np.arange(m) + 0.5) / m
            L = np.stack([2 * (tau - 0.5) * (tau - 1), -4 * tau * (tau - 1), 2 * tau * (tau - 0.5)])  # Lagrange at 0, ½, 1
            tx, ty = px.T @ L, py.T @ L  # (n, m)
        else:
            tx, ty = px.T, py.T
        mx, my = self.motion_px[i, 0], self.motion_px[i, 1]
        tx, ty = tx + mx, ty + my
        mean_x, mean_y = tx.mean(axis=1), ty.mean(axis=1)
        disk = sr.disk_offsets(cfg.defocus_arcsec / self.scale_x_arcsec, sigma_px)
        cloud = self.clouds.get(i)
        trans = self.cloud_transmission(cloud, mean_x, mean_y)
        flux = cfg.zero_point_e_per_s_m2 * cfg.collecting_area_m2 * cfg.exptime_s * 10 ** (-0.4 * self.star_mag[sel]) * trans
        psf = sr.PSF_GAUSSIAN if cfg.psf == "gaussian" else sr.PSF_MOFFAT
        extent = np.hypot(tx.max(1) - tx.min(1), ty.max(1) - ty.min(1)) / 2 + np.abs(disk).max()
        hw, rpsf = sr.stamp_half_width_px(flux, self.fwhm_px, psf, cfg.moffat_beta, extent)
        inside = ok & (mean_x > -hw) & (mean_x < cfg.nx - 1 + hw) & (mean_y > -hw) & (mean_y < cfg.ny - 1 + hw)
        keep = np.flatnonzero(inside)
        xs = (tx[keep][:, :, None] + disk[None, None, :, 0]).reshape(len(keep), -1)
        ys = (ty[keep][:, :, None] + disk[None, None, :, 1]).reshape(len(keep), -1)
        star_e = np.zeros((cfg.ny, cfg.nx), np.float32)
        alpha = sr.moffat_alpha(self.fwhm_px, cfg.moffat_beta) if psf == sr.PSF_MOFFAT else 0.0
        nsub = 3 if self.fwhm_px >= 2.0 else 5
        rcore = 3.0 * self.fwhm_px + extent[keep]
        sr.render_stars(star_e, np.ascontiguousarray(xs), np.ascontiguousarray(ys), flux[keep].astype(float),
                        hw[keep], rpsf[keep] + 1.0, rcore, psf, sigma_px, alpha, float(cfg.moffat_beta), nsub)
        tm["stars"] = time.perf_counter()
        n_cosmic = 0
        cosmic_tracks: list = []
        stars_only = None
        if self.defects_on and not cfg.noise_free:
            stars_only = self._defect_noise_model().work()[3]
            np.copyto(stars_only, star_e)
        if not cfg.noise_free:
            np.add.at(star_e, (self.hot_y, self.hot_x), (self.hot_rate_e_per_s * cfg.exptime_s).astype(np.float32))
            n_cosmic = self._cosmics(star_e, i, record=cosmic_tracks)
        nm = self._noise_model()
        dtype = np.uint16 if cfg.dtype == "uint16" else np.float32
        frame_defects = None
        if cfg.noise_free:
            data = nm.expected(star_e, dtype=dtype)
        else:
            seed = int(self._rng("pixels", i).integers(0, 2**32 - 1))
            if self.defects_on:
                data, frame_defects = self._render_defects(i, star_e, stars_only, seed, dtype, cosmic_tracks)
            elif dtype == np.uint16:
                data = nm.expose(star_e, seed, dtype=np.uint16)
            else:
                data = nm.expose(star_e, seed, dtype=np.float32)
        if frame_defects is None:
            frame_defects = self._frame_defects_record(i, [], cosmic_tracks, [], [])
        tm["noise"] = time.perf_counter()
        truth = self._truth_record(i, sel[keep], mean_x[keep], mean_y[keep], flux[keep], trans[keep],
                                   int(tx.shape[1]), n_cosmic, frame_defects)
        tm["truth"] = time.perf_counter()
        keys = list(tm)
        #: seconds spent in the stages of the last render (apparent places, star stamps, noise, truth)
        self.last_timing_s = {k: tm[k] - tm[p] for p, k in zip(keys, keys[1:])}
        self.last_timing_s["total"] = tm["truth"] - tm["start"]
        return data, truth

    def _truth_record(self, i, gi, x_px, y_px, flux_e, trans, substeps, n_cosmic, frame_defects) -> dict:
        """The truth record of frame ``i``: ``gi`` the listed stars (indices into the session's
        stars), their mean pixels ``x_px``, ``y_px`` (origin 0, with the image motion), electrons
        ``flux_e`` and cloud transmission ``trans``; ``substeps`` along the trail."""
        mx, my = self.motion_px[i, 0], self.motion_px[i, 1]
        stars = {"catalog_id": [int(c) if ic else None for c, ic in zip(self.star_id[gi], self.star_in_cat[gi])],
                 "in_catalog": self.star_in_cat[gi].tolist(),
                 "x_px": np.round(x_px, 6).tolist(), "y_px": np.round(y_px, 6).tolist(),
                 "mag": np.round(self.star_mag[gi], 4).tolist(), "flux_e": np.round(flux_e, 2).tolist(),
                 "transmission": np.round(trans, 6).tolist()}
        truth = {"file": frame_name(i), "index": i,
                 "t_start_utc": self.t_start[i].isot, "t_mid_utc": self.t_mid[i].utc.isot,
                 "t_start_header_utc": self.t_start_header[i].utc.isot,
                 "timing_error_s": float(self.timing_error_s[i]),
                 "rotation_deg": float(self.theta_deg[i]), "rotatang_deg": float(self.rotatang_deg[i]),
                 "encoder_eccentricity_error_arcsec": float(self.encoder_eccentricity_deg[i]) * 3600.0,
                 **self.frame_geometry(i),
                 "image_motion_x_px": float(mx), "image_motion_y_px": float(my),
                 "image_motion_x_arcsec": float(self.motion_arcsec[i, 0]),
                 "image_motion_y_arcsec": float(self.motion_arcsec[i, 1]),
                 "image_motion_east_arcsec": float(self.motion_en_arcsec[i, 0]),
                 "image_motion_north_arcsec": float(self.motion_en_arcsec[i, 1]),
                 "trail_substeps": substeps, "cosmic_rays": n_cosmic, "cloud": self.clouds.get(i),
                 "zenith_ra_deg": float(self.zenith_ra_deg[i]), "zenith_dec_deg": float(self.zenith_dec_deg[i]),
                 "n_stars": len(gi), "n_catalog_stars": int(self.star_in_cat[gi].sum()),
                 "stars": stars, "defects": frame_defects}
        if frame_defects.get("bleeding"):
            self._bleeding_stars(frame_defects["bleeding"], x_px, y_px, flux_e, stars)
        return truth

    def _cosmics(self, star_e, i, record=None) -> int:
        """Cosmic-ray tracks (straight, 0–15 px long, ~1500 e- per px) added to ``star_e``;
        ``record`` (a list) receives each track's (pixels x, pixels y, electrons)."""
        cfg = self.cfg
        rng = self._rng("cosmic", i)
        area_cm2 = cfg.nx * cfg.pixel_size_x_um * cfg.ny * cfg.pixel_size_y_um * 1e-8
        n = int(rng.poisson(cfg.cosmic_rate_per_cm2_s * area_cm2 * max(cfg.exptime_s, 0.0)))
        for _ in range(n):
            x0, y0 = rng.uniform(0, cfg.nx - 1), rng.uniform(0, cfg.ny - 1)
            length, ang = rng.uniform(0, 15), rng.uniform(0, 2 * math.pi)
            k = max(int(length * 2), 1)
            t = np.linspace(0, length, k)
            xx = np.clip(np.rint(x0 + t * math.cos(ang)), 0, cfg.nx - 1).astype(int)
            yy = np.clip(np.rint(y0 + t * math.sin(ang)), 0, cfg.ny - 1).astype(int)
            dep = rng.lognormal(math.log(1500.0), 0.5) / 2 * np.ones(k)
            np.add.at(star_e, (yy, xx), dep.astype(np.float32))
            if record is not None:
                record.append((xx, yy, float(dep.sum())))
        return n

    # ------------------------------------------------------------------ detector defects
    def _setup_defects(self):
        """The defects fixed on the sensor for the session, each kind from its own stream."""
        cfg = self.cfg
        p = self.defect_params = cfg.defect_params()
        self.defects_on = cfg.defects_active
        if not self.defects_on:  # nothing rendered, nothing listed
            p = {**p, **{k: 0 for k in ("defect_hot_pixels", "defect_fixed_pixels", "defect_saturated_pixels",
                                        "defect_warm_clusters", "defect_hot_columns", "defect_cold_columns",
                                        "defect_trail_fraction")}}
        nx, ny, npx = cfg.nx, cfg.ny, cfg.nx * cfg.ny
        # extra dark-rate hot pixels
        rng = self._rng("defect_hot")
        n = int(p["defect_hot_pixels"])
        idx = rng.choice(npx, size=n, replace=False) if n else np.zeros(0, np.int64)
        self.dhot_y, self.dhot_x = np.divmod(idx, nx)
        self.dhot_rate_e_per_s = float(p["defect_hot_rate_e_per_s"]) * rng.lognormal(0.0, 1.0, n)
        # pixels stuck at a fixed level (below the ADC ceiling) or at adc_max
        rng = self._rng("defect_fixed")
        nf, ns = int(p["defect_fixed_pixels"]), int(p["defect_saturated_pixels"])
        idx = rng.choice(npx, size=nf + ns, replace=False) if nf + ns else np.zeros(0, np.int64)
        self.fixed_y, self.fixed_x = np.divmod(idx, nx)
        lo, hi = math.ceil(cfg.defect_fixed_level_min_adu), math.floor(cfg.defect_fixed_level_max_adu)
        self.fixed_level_adu = np.concatenate([rng.integers(lo, max(hi, lo) + 1, nf),
                                               np.full(ns, int(cfg.adc_max))]).astype(np.int64)
        # warm clusters (2 x 2 or 3 x 3)
        rng = self._rng("defect_warm")
        nw = int(p["defect_warm_clusters"])
        size = np.where(rng.random(nw) < 0.6, 2, 3)
        wx0 = rng.integers(0, nx - 2, nw) if nw else np.zeros(0, np.int64)
        wy0 = rng.integers(0, ny - 2, nw) if nw else np.zeros(0, np.int64)
        rate = float(p["defect_warm_rate_e_per_s"]) * rng.lognormal(0.0, 0.5, nw)
        self.warm_clusters = {"x0_px": wx0.tolist(), "y0_px": wy0.tolist(), "size_px": size.tolist(),
                              "rate_e_per_s": np.round(rate, 2).tolist()}
        wx, wy, wr = [], [], []
        for k in range(nw):
            gy, gx = np.mgrid[0:size[k], 0:size[k]]
            wx.append(wx0[k] + gx.ravel())
            wy.append(wy0[k] + gy.ravel())
            wr.append(rate[k] * rng.uniform(0.5, 1.5, size[k] ** 2))
        cat = (lambda a, t: np.concatenate(a).astype(t) if a else np.zeros(0, t))
        self.warm_x, self.warm_y, self.warm_rate_e_per_s = cat(wx, np.int64), cat(wy, np.int64), cat(wr, float)
        # hot columns (constant ADU offset) and cold columns, whole or from a defect row to the top
        rng = self._rng("defect_columns")
        nh, nc = int(p["defect_hot_columns"]), int(p["defect_cold_columns"])
        cols = rng.choice(nx - 4, size=nh + nc, replace=False) + 2 if nh + nc else np.zeros(0, np.int64)
        self.hot_columns, self.cold_columns = [], []
        for k, x in enumerate(cols):
            y0 = int(rng.integers(0, ny // 2)) if rng.random() < 0.5 else 0
            if k < nh:
                off = max(1, int(round(float(p["defect_hot_column_adu"]) * rng.uniform(0.5, 1.5))))
                self.hot_columns.append({"x_px": int(x), "y_start_px": y0, "y_end_px": ny - 1, "offset_adu": off})
            else:
                self.cold_columns.append({"x_px": int(x), "y_start_px": y0, "y_end_px": ny - 1,
                                          "factor": float(cfg.defect_cold_column_factor)})
        # amplifier glow from one corner, vignetting about the principal point
        rng = self._rng("defect_glow")
        corner = int(rng.integers(0, 4))
        gx, gy = (0.0 if corner in (0, 2) else nx - 1.0), (0.0 if corner in (0, 1) else ny - 1.0)
        self.glow = {"x_px": gx, "y_px": gy, "peak_e": float(p["defect_glow_e_per_s"]) * cfg.exptime_s,
                     "length_px": float(cfg.defect_glow_length) * nx,
                     "formula": "glow_e = peak_e * exp(-hypot(x - x_px, y - y_px) / length_px)"}
        ppx, ppy = self.poses[0].pp_x_px, self.poses[0].pp_y_px
        rc2 = (math.hypot(nx - 1, ny - 1) / 2.0) ** 2
        self.vignetting = {"center_x_px": ppx, "center_y_px": ppy, "corner_falloff": float(p["defect_vignetting"]),
                           "k_per_px2": float(p["defect_vignetting"]) / rc2,
                           "formula": "v = max(0, 1 - k_per_px2 * ((x - center_x_px)^2 + (y - center_y_px)^2)); "
                                      "multiplies the sky photons and the stars (not dark current)"}
        # per frame: bias offsets, the frames with trails
        self.bias_offset_adu = np.rint(self._rng("defect_bias").normal(0.0, float(p["defect_bias_jitter_adu"]),
                                                                       self.n)).astype(np.int64)
        frac = float(p["defect_trail_fraction"])
        k = min(self.n, max(1, int(round(frac * self.n)))) if frac > 0 and p["defect_trails_per_frame"] > 0 else 0
        self.trail_frames = sorted(int(f) for f in self._rng("defect_trail_frames").choice(self.n, size=k, replace=False)) \
            if k else []
        fw = float(p["defect_full_well_e"])
        self.defect_full_well_e = min(fw, cfg.full_well_e) if fw > 0 else float(cfg.full_well_e)
        self._static_add = None

    def _defect_noise_model(self) -> "sr.DefectNoise":
        if self._defect_noise is None:
            cfg = self.cfg
            v, g = self.vignetting, self.glow
            self._defect_noise = sr.DefectNoise(
                self._noise_model(), dark_e=cfg.dark_e_per_s * cfg.exptime_s,
                vignetting=(v["k_per_px2"], v["center_x_px"], v["center_y_px"]),
                glow=(g["peak_e"], g["x_px"], g["y_px"], g["length_px"]),
                full_well_e=self.defect_full_well_e, blooming=bool(self.defect_params["defect_blooming"]))
            # the dark charge of the extra hot pixels and warm clusters (sparse)
            self._static_add = ((np.concatenate([self.dhot_y, self.warm_y]), np.concatenate([self.dhot_x, self.warm_x])),
                                (np.concatenate([self.dhot_rate_e_per_s, self.warm_rate_e_per_s])
                                 * cfg.exptime_s).astype(np.float32))
        return self._defect_noise

    def _render_defects(self, i, star0, stars, seed, dtype, rate_cosmics):
        """Frame ``i`` with its defects on top of the defect-free twin (``star0``: the twin's
        non-sky electrons, ``stars``: the stars' part, ``seed``: the twin's pixel seed)."""
        cfg = self.cfg
        dn = self._defect_noise_model()
        add = dn.work()[4]
        add.fill(0.0)
        np.add.at(add, self._static_add[0], self._static_add[1])
        trails = self._trails(i, add, dn)
        dcos = self._defect_cosmics(i, add)
        dseed = int(self._rng("defect_noise", i).integers(0, 2**32 - 1))
        off = int(self.bias_offset_adu[i])
        out, bled = dn.expose(star0, stars, add, seed, dseed, dtype=dtype, offset_adu=off)
        # after the ADC: column offsets, cold columns, stuck pixels
        level0 = cfg.bias_adu + off
        for c in self.hot_columns:
            sl = np.s_[c["y_start_px"]:c["y_end_px"] + 1, c["x_px"]]
            out[sl] = np.clip(out[sl].astype(np.float64) + c["offset_adu"], 0, cfg.adc_max)
        for c in self.cold_columns:
            sl = np.s_[c["y_start_px"]:c["y_end_px"] + 1, c["x_px"]]
            out[sl] = np.clip(np.floor(level0 + (out[sl].astype(np.float64) - level0) * c["factor"] + 0.5), 0, cfg.adc_max)
        out[self.fixed_y, self.fixed_x] = self.fixed_level_adu
        bleeding = self._bled_regions(bled) if bled is not None else []
        return out, self._frame_defects_record(i, trails, rate_cosmics, dcos, bleeding)

    def _trails(self, i, add, dn) -> list:
        """Satellite/aircraft trails of frame ``i`` (straight across the frame, Gaussian
        cross-section of about the PSF's width) added to ``add`` (vignetted)."""
        if i not in self.trail_frames:
            return []
        cfg, p = self.cfg, self.defect_params
        rng = self._rng("defect_trail", i)
        nx, ny = cfg.nx, cfg.ny
        sigma0 = self.fwhm_px / (2 * math.sqrt(2 * math.log(2)))
        k_v, cx, cy = dn.vig
        out = []
        for _ in range(int(p["defect_trails_per_frame"])):
            xc, yc = rng.uniform(0.1, 0.9) * (nx - 1), rng.uniform(0.1, 0.9) * (ny - 1)
            ang = rng.uniform(0.0, math.pi)
            sig = sigma0 * rng.uniform(1.0, 1.6)
            dens = float(p["defect_trail_e_per_px"]) * rng.lognormal(0.0, 0.5)
            ux, uy = math.cos(ang), math.sin(ang)
            # where the line enters and leaves the sensor [-0.5, n - 0.5]
            t0, t1 = -1e18, 1e18
            for c, u_, n_ in ((xc, ux, nx), (yc, uy, ny)):
                if abs(u_) > 1e-12:
                    a, b = (-0.5 - c) / u_, (n_ - 0.5 - c) / u_
                    t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
            horiz = abs(ux) >= abs(uy)
            along = np.arange(nx if horiz else ny, dtype=float)
            cos_ = abs(ux) if horiz else abs(uy)
            h = int(math.ceil(5 * sig / cos_)) + 1
            if horiz:
                line = yc + (along - xc) * uy / ux
            else:
                line = xc + (along - yc) * ux / uy
            across = np.rint(line)[:, None] + np.arange(-h, h + 1)[None, :]
            d = (across - line[:, None]) * cos_
            val = dens / (math.sqrt(2 * math.pi) * sig) * np.exp(-0.5 * (d / sig) ** 2)
            A = np.broadcast_to(along[:, None], across.shape)
            X, Y = (A, across) if horiz else (across, A)
            ok = (X >= 0) & (X <= nx - 1) & (Y >= 0) & (Y <= ny - 1) & (val > 1e-3)
            X, Y, val = X[ok].astype(np.int64), Y[ok].astype(np.int64), val[ok]
            v = np.clip(1.0 - k_v * ((X - cx) ** 2 + (Y - cy) ** 2), 0.0, None)
            np.add.at(add, (Y, X), (val * v).astype(np.float32))
            out.append({"x0_px": xc + t0 * ux, "y0_px": yc + t0 * uy, "x1_px": xc + t1 * ux, "y1_px": yc + t1 * uy,
                        "angle_deg": math.degrees(ang), "sigma_px": sig, "fwhm_px": sig * 2 * math.sqrt(2 * math.log(2)),
                        "e_per_px": dens})
        return out

    def _defect_cosmics(self, i, add) -> list:
        """Extra cosmic-ray hits of frame ``i`` (spots and tracks up to ~80 px, the charge shared
        bilinearly between neighbouring pixels) added to ``add``; returns (x, y, electrons)."""
        cfg = self.cfg
        mean = float(self.defect_params["defect_cosmics_per_frame"])
        if mean <= 0:
            return []
        rng = self._rng("defect_cosmic", i)
        nx, ny = cfg.nx, cfg.ny
        out = []
        for _ in range(int(rng.poisson(mean))):
            x0, y0 = rng.uniform(0, nx - 1), rng.uniform(0, ny - 1)
            ang = rng.uniform(0, 2 * math.pi)
            if rng.random() < 0.45:  # a spot (near-normal incidence)
                length = rng.uniform(0.0, 1.5)
                total = rng.lognormal(math.log(2000.0), 0.6)
            else:  # a track (grazing)
                length = min(rng.exponential(12.0) + 2.0, 80.0)
                total = rng.lognormal(math.log(1200.0), 0.5) * length
            m = max(2, int(math.ceil(2 * length)) + 1)
            t = np.linspace(0.0, length, m)
            px = np.clip(x0 + t * math.cos(ang), 0, nx - 1)
            py = np.clip(y0 + t * math.sin(ang), 0, ny - 1)
            ix, iy = np.minimum(np.floor(px).astype(np.int64), nx - 2), np.minimum(np.floor(py).astype(np.int64), ny - 2)
            fx, fy = px - ix, py - iy
            q = total / m
            X = np.concatenate([ix, ix + 1, ix, ix + 1])
            Y = np.concatenate([iy, iy, iy + 1, iy + 1])
            W = np.concatenate([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]) * q
            keep = W > 1.0
            X, Y, W = X[keep], Y[keep], W[keep]
            np.add.at(add, (Y, X), W.astype(np.float32))
            u = np.unique(Y * nx + X)
            out.append((u % nx, u // nx, float(W.sum())))
        return out

    def _bled_regions(self, bled) -> list:
        """Connected regions of saturated / bled pixels: bounding boxes and sizes.  ``bled``:
        (columns, mask in these columns); charge moves along columns only."""
        from scipy import ndimage

        cols, sub = bled
        # neighbouring columns side by side, a blank column between the others
        gap = np.concatenate([[0], np.cumsum(np.diff(cols) > 1)])
        pos = np.arange(len(cols)) + gap
        wide = np.zeros((sub.shape[0], pos[-1] + 1), np.uint8)
        wide[:, pos] = sub
        lab, _ = ndimage.label(wide, structure=np.ones((3, 3), int))
        xmap = np.full(wide.shape[1], -1)
        xmap[pos] = cols
        res = []
        for k, sl in enumerate(ndimage.find_objects(lab)):
            xs = xmap[sl[1]]
            xs = xs[xs >= 0]
            res.append({"x_min_px": int(xs.min()), "x_max_px": int(xs.max()),
                        "y_min_px": int(sl[0].start), "y_max_px": int(sl[0].stop - 1),
                        "n_px": int((lab[sl] == k + 1).sum())})
        return res

    def _bleeding_stars(self, regions, x, y, flux, stars) -> None:
        """Name the star behind each saturated region (the brightest star inside it)."""
        for r in regions:
            inside = np.flatnonzero((x >= r["x_min_px"] - 2) & (x <= r["x_max_px"] + 2)
                                    & (y >= r["y_min_px"] - 2) & (y <= r["y_max_px"] + 2))
            if inside.size:
                j = int(inside[np.argmax(flux[inside])])
                r.update({"star_index": j, "catalog_id": stars["catalog_id"][j], "x_px": float(x[j]),
                          "y_px": float(y[j]), "flux_e": float(flux[j])})
            else:
                r.update({"star_index": None, "catalog_id": None, "x_px": None, "y_px": None, "flux_e": None})
            r["bleeding"] = bool(self.defect_params["defect_blooming"]) and r["y_max_px"] > r["y_min_px"] + 1

    def _frame_defects_record(self, i, trails, rate_cosmics, defect_cosmics, bleeding) -> dict:
        both = [("rate", c) for c in rate_cosmics] + [("defect", c) for c in defect_cosmics]
        return {"bias_offset_adu": int(self.bias_offset_adu[i]) if self.defects_on else 0,
                "trails": trails,
                "cosmics": {"source": [s for s, _ in both],
                            "x_px": [round(float(np.mean(c[0])), 3) for _, c in both],
                            "y_px": [round(float(np.mean(c[1])), 3) for _, c in both],
                            "electrons": [round(c[2], 1) for _, c in both],
                            "pixels_x": [np.asarray(c[0]).tolist() for _, c in both],
                            "pixels_y": [np.asarray(c[1]).tolist() for _, c in both]},
                "bleeding": bleeding}

    def defects_truth(self) -> dict:
        """The session's defects block of truth.json (pixels origin 0)."""
        cfg, p = self.cfg, self.defect_params
        kinds = ["dark"] * len(self.dhot_x)
        nf = int(p["defect_fixed_pixels"])
        kinds += ["fixed"] * nf + ["saturated"] * (len(self.fixed_x) - nf)
        on = self.defects_on
        return {
            "preset": cfg.defects, "active": on, "parameters": p,
            "full_well_e": self.defect_full_well_e if on else float(cfg.full_well_e),
            "blooming": bool(p["defect_blooming"]),
            "hot_pixels": {"x_px": np.concatenate([self.dhot_x, self.fixed_x]).tolist(),
                           "y_px": np.concatenate([self.dhot_y, self.fixed_y]).tolist(),
                           "kind": kinds,
                           "rate_e_per_s": np.round(self.dhot_rate_e_per_s, 2).tolist() + [None] * len(self.fixed_x),
                           "level_adu": [None] * len(self.dhot_x) + self.fixed_level_adu.tolist()},
            "warm_clusters": self.warm_clusters,
            "hot_columns": self.hot_columns, "cold_columns": self.cold_columns,
            "vignetting": self.vignetting if p["defect_vignetting"] > 0 else None,
            "glow": self.glow if p["defect_glow_e_per_s"] > 0 else None,
            "trail_frames": self.trail_frames,
            "bias_offset_adu": self.bias_offset_adu.tolist() if on else [0] * self.n,
            "notes": "hot_pixels lists the defect preset's pixels; derived.hot_pixels the dark-rate hot pixels of "
                     "every session; per frame: frames[i].defects (bias offset, trails, cosmic rays of both "
                     "sources with their pixels, saturated/bleeding regions with their star)",
        }

    def header(self, i: int, truth: dict | None = None):
        """The frame-contract FITS header of frame ``i``."""
        from .frames import make_header

        cfg = self.cfg
        geo = truth if truth is not None else self.frame_geometry(i)
        rot = float(self.rotatang_deg[i]) % 360.0
        return make_header(
            date_obs=self.t_start_header[i], exptime_s=cfg.exptime_s, focal_length_mm=cfg.focal_length_mm,
            pixel_size_x_um=cfg.pixel_size_x_um, pixel_size_y_um=cfg.pixel_size_y_um,
            site_lat_deg=cfg.lat_deg, site_lon_deg=_lon180(cfg.lon_deg),
            site_height_m=cfg.height_m, rotation_deg=rot,
            tilt_x_arcsec=geo["tilt_x_arcsec"], tilt_y_arcsec=geo["tilt_y_arcsec"],
            pressure_hpa=cfg.pressure_used_hpa, temperature_c=cfg.temperature_c,
            humidity_pct=cfg.humidity_pct,
            extra={"IMAGETYP": ("LIGHT", "frame type"), "SIMULATE": (True, "written by dzc simulate"),
                   "FRAMENO": (i, "frame index in the session (0-based)"),
                   "GAIN": (cfg.gain_e_per_adu, "[e-/ADU] detector gain"),
                   "RDNOISE": (cfg.read_noise_e, "[e-] read noise")})

    # ------------------------------------------------------------------ the session
    def write_catalog(self, path) -> Path:
        """Write the session's catalogue stars as a dzc catalogue store (for a synthetic
        catalogue: ``dzc solve DIR --catalog DIR/synthetic_catalog.dzcat``)."""
        from .catalog import write_store

        stars = self.catalog_stars
        if "sigma_pos_mas" in stars.dtype.names:
            stars = stars.copy()
            stars["sigma_pos_mas"] = np.where(stars["sigma_pos_mas"] > 0, stars["sigma_pos_mas"], 0.05)
            stars["sigma_pm_masyr"] = np.where(stars["sigma_pm_masyr"] > 0, stars["sigma_pm_masyr"], 0.05)
        return write_store(path, stars, {"name": f"dzc simulate {self.catalog_name} catalogue (seed {self.cfg.seed})",
                                         "source": "dzc.simulate.synthetic_catalog"})

    def truth_header(self) -> dict:
        cfg = self.cfg
        from . import __version__

        return {
            "software_version": __version__, "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "pixel_origin": 0,
            "conventions": "pixels origin 0 (centre of the first pixel), x = column, y = row; "
                           "longitudes east-positive; star x_px, y_px = mean position during the exposure "
                           "including the frame's image motion (subtract image_motion_*_px for the geometric one); "
                           "t_start_utc, t_mid_utc = the true epochs (stars rendered at them), t_start_header_utc = "
                           "the written DATE-OBS = true start + timing_error_s; image_motion_east/north_arcsec = the "
                           "frame's whole-frame displacement on the sky towards local east/north",
            "config": cfg.to_dict(),
            "astronomical_latitude_deg": self.phi_deg, "astronomical_longitude_deg": self.lam_deg,
            "geodetic_latitude_deg": cfg.lat_deg, "geodetic_longitude_deg": cfg.lon_deg,
            "geodetic_height_m": cfg.height_m, "xi_arcsec": cfg.xi_arcsec, "eta_arcsec": cfg.eta_arcsec,
            "derived": {
                "pixel_scale_x_arcsec": self.scale_x_arcsec, "pixel_scale_y_arcsec": self.scale_y_arcsec,
                "psf_fwhm_px": self.fwhm_px, "k1": cfg.k1, "pressure_hpa": cfg.pressure_used_hpa,
                "decentering_corner_px": cfg.decentering_corner_px,
                "instrument_model": INSTRUMENT_MODEL,
                "sky_e_per_px": self.sky_e, "collecting_area_m2": cfg.collecting_area_m2,
                "image_motion_mode": "sky (east, north)" if self.image_motion_on_sky else "image axes (x, y)",
                "rotation_axis_itrs": self.A0.tolist(), "plumb_line_itrs": self.U.tolist(),
                "catalog": self.catalog_name, "catalog_limit_mag": self.catalog_limit_mag,
                "catalog_stars_in_session_cone": self.n_catalog_stars,
                "faint_stars_in_session_cone": self.n_faint_stars,
                "session_cone_deg": [self.cone_ra_deg, self.cone_dec_deg, self.cone_radius_deg],
                "hot_pixels": {"x_px": self.hot_x.tolist(), "y_px": self.hot_y.tolist(),
                               "rate_e_per_s": np.round(self.hot_rate_e_per_s, 2).tolist()},
                "apparent_places": "astropy SkyCoord.apply_space_motion -> AltAz at EarthLocation(Lambda, Phi, h) "
                                   "with refraction (pressure, temperature, relative_humidity, obswl)",
            },
            "defects": self.defects_truth(),
        }

    def run(self, outdir, *, overwrite: bool = False, progress=None) -> dict:
        """Write frame_000.fits, … and truth.json into ``outdir``; return the truth.

        ``progress(done, total, label)`` is called after each frame (see dzc.progress).  On an
        error the frames written so far are removed again."""
        from .frames import write_frame

        outdir = Path(outdir)
        prepare_outdir(outdir, overwrite=overwrite)
        truth = self.truth_header()
        truth["frames"] = []
        written = []
        try:
            for i in range(self.n):
                if i % self.APPARENT_BATCH_FRAMES == 0:
                    self.prepare_apparent(range(i, min(i + self.APPARENT_BATCH_FRAMES, self.n)))
                data, ft = self.render(i)
                path = outdir / frame_name(i)
                write_frame(path, data, self.header(i, ft), overwrite=True)
                written.append(path)
                truth["frames"].append(ft)
                if progress is not None:
                    progress(i + 1, self.n, path.name)
            if self.catalog_name == "synthetic":
                written.append(self.write_catalog(outdir / SYNTHETIC_STORE))
                truth["derived"]["catalog_store"] = SYNTHETIC_STORE
            write_json_atomic(outdir / "truth.json", truth, indent=None)   # compact
        except BaseException:
            for p in written:
                p.unlink(missing_ok=True)
            raise
        return truth


def _lon180(lon_deg: float) -> float:
    """Longitude in (−180, 180] deg (unchanged, bit for bit, when already there)."""
    if -180.0 < lon_deg <= 180.0:
        return float(lon_deg)
    v = (lon_deg + 180.0) % 360.0 - 180.0
    return 180.0 if v == -180.0 else v


def _sph(lon, lat):
    from astropy.coordinates import UnitSphericalRepresentation

    return UnitSphericalRepresentation(lon=lon, lat=lat)


#: the instrument-defect conventions, as written to truth.json (derived.instrument_model)
INSTRUMENT_MODEL = (
    "TILTX, TILTY = diag(tilt_scale_x, tilt_scale_y) R(a) (tilt_true_x, tilt_true_y) + tilt_zero + noise, "
    "R(a) = [[cos a, sin a], [-sin a, cos a]], a = tilt_axes_angle_deg (meter x = cos a ux + sin a uy); "
    "tilt_meter_true_x/y_arcsec = the first term; ROTATANG = rotation_deg + e sin(rotation_deg - phase) + noise, "
    "e = encoder_eccentricity_arcsec, phase = encoder_eccentricity_phase_deg (encoder_eccentricity_error_arcsec "
    "= the second term); pixel = principal point + f (X (1 + k1 r^2) + 2 p1 X Y + p2 (r^2 + 2 X^2), "
    "Y (1 + k1 r^2) + p1 (r^2 + 2 Y^2) + 2 p2 X Y), X, Y gnomonic about the optical axis, p1, p2 = "
    "distortion_p1/p2; DATE-OBS = true start + clock_offset_s + jitter (timing_error_s = DATE-OBS - t_start_utc)")

#: file name of the synthetic catalogue written beside a session simulated with one
SYNTHETIC_STORE = "synthetic_catalog.dzcat"


def frame_name(i: int) -> str:
    return f"frame_{i:03d}.fits"


def _old_outputs(outdir: Path, overwrite: bool) -> list[Path]:
    """The frames and truth files in ``outdir`` (refused unless ``overwrite``); nothing is changed."""
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise SessionError("exists and is not a folder", outdir)
    if not outdir.is_dir():
        return []
    old = sorted(p for p in outdir.iterdir() if p.is_file() and (
        p.name.lower().endswith((".fits", ".fit", ".fts", ".fz")) or p.name in ("truth.json", SYNTHETIC_STORE)))
    if old and not overwrite:
        raise SessionError(f"holds {len(old)} frame/truth file(s) already (e.g. {old[0].name}); "
                           f"use --overwrite or another folder", outdir)
    return old


def check_outdir(outdir, *, overwrite: bool) -> None:
    """Refuse an output folder that cannot be used, before any work (nothing is created)."""
    _old_outputs(Path(outdir), overwrite)


def prepare_outdir(outdir: Path, *, overwrite: bool) -> None:
    """Create ``outdir``; refuse one that holds frames or a truth.json unless ``overwrite``
    (then the old frame_*.fits and truth.json are removed)."""
    outdir = Path(outdir)
    old = _old_outputs(outdir, overwrite)
    if outdir.is_dir():
        for p in old:
            if p.name in ("truth.json", SYNTHETIC_STORE) or (p.name.startswith("frame_") and p.name.endswith(".fits")):
                p.unlink()
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SessionError(f"cannot create the folder ({exc.strerror})", outdir) from None


# --------------------------------------------------------------------------- public API

def simulate_session(outdir, config: SimConfig | None = None, *, catalog=None, overwrite: bool = False,
                     progress=None) -> dict:
    """Simulate a session into ``outdir`` (frame_000.fits, … and truth.json beside them).

    Returns the truth dictionary (also written to ``outdir/truth.json``): every parameter, the
    true Φ, Λ (deg), ξ, η (arcsec), and per frame the file, the true turn, ROTATANG, the pixels
    (origin 0) of the rotation axis, the plumb line and the principal point, the tilts, the
    image motion, the cloud mask and every rendered star (catalog_id — null for non-catalogue
    stars —, in_catalog, mean x_px, y_px during the exposure, mag, flux_e, transmission)."""
    cfg = config or SimConfig()
    return SessionSimulator(cfg, catalog=catalog).run(outdir, overwrite=overwrite, progress=progress)


def render_frame(config: SimConfig | None = None, index: int = 0, *, catalog=None) -> tuple[np.ndarray, dict]:
    """Render one frame of the session described by ``config`` to an array ``data[y, x]`` (ADU)
    and return it with its truth record (see :func:`simulate_session`)."""
    return SessionSimulator(config or SimConfig(), catalog=catalog).render(index)
