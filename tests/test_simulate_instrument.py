"""Instrument defects of the session simulator (dzc.simulate, issue 17 point 4): tiltmeter
calibration (scale, axis angle), encoder eccentricity, decentering distortion, clock offset.

Forward model only (no solver): every effect is checked against its formula in
docs/simulate.md, with the noise recovered from the default-config twin of the same seed.
Small preset, synthetic catalogue, no faint stars: cheap.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from astropy.time import Time

from dzc.errors import DzcError
from dzc.simulate import ARCSEC, CameraPose, SessionSimulator, SimConfig, decentering

ANGLES = (0.0, 45.0, 120.0, 180.0, 225.0, 300.0)


def small(**kw) -> SimConfig:
    base = dict(catalog="synthetic", faint_mag_max=10.0, scheme="list", rotation_angles_deg=ANGLES, seed=11)
    return SimConfig.preset("small", **{**base, **kw})


@pytest.fixture(scope="module")
def twin():
    """The default-config session every other one is compared with."""
    return SessionSimulator(small())


def _stream(seed: int, purpose: str) -> np.random.Generator:
    """The simulator's random stream of this purpose (re-derived here, not imported)."""
    return np.random.default_rng([seed, sum((k + 1) * ord(ch) for k, ch in enumerate(purpose)), 0])


def _seconds(a: str, b: str) -> float:
    return float((Time(a, scale="utc") - Time(b, scale="utc")).to_value("s"))


# --------------------------------------------------------------------------- defaults

def test_defaults_give_exactly_the_old_values(twin):
    """Tilt reading = true + zero + noise, ROTATANG = θ + noise, DATE-OBS = true start, all bit
    for bit, with the noise re-drawn from the session's own "instrument" stream."""
    cfg, n = twin.cfg, twin.n
    assert (cfg.tilt_scale_x, cfg.tilt_scale_y, cfg.tilt_axes_angle_deg, cfg.encoder_eccentricity_arcsec,
            cfg.distortion_p1, cfg.distortion_p2, cfg.clock_offset_s) == (1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    rng = _stream(cfg.seed, "instrument")
    theta = np.array(ANGLES) + rng.normal(0, cfg.rotation_error_arcsec, n) / 3600.0
    rot = theta + rng.normal(0, cfg.encoder_noise_arcsec, n) / 3600.0
    rng.normal(0, cfg.axis_wobble_arcsec, (n, 2))
    tilt_noise = rng.normal(0, cfg.tilt_noise_arcsec, (n, 2))
    assert np.array_equal(twin.theta_deg, theta) and np.array_equal(twin.rotatang_deg, rot)
    for i in range(n):
        g, h = twin.frame_geometry(i), twin.header(i)
        assert g["tilt_x_arcsec"] == g["tilt_true_x_arcsec"] + cfg.tilt_zero_x_arcsec + tilt_noise[i, 0]
        assert g["tilt_y_arcsec"] == g["tilt_true_y_arcsec"] + cfg.tilt_zero_y_arcsec + tilt_noise[i, 1]
        assert (g["tilt_meter_true_x_arcsec"], g["tilt_meter_true_y_arcsec"]) == \
            (g["tilt_true_x_arcsec"], g["tilt_true_y_arcsec"])
        assert h["TILTX"] == g["tilt_x_arcsec"] and h["TILTY"] == g["tilt_y_arcsec"]
        assert h["ROTATANG"] == rot[i] % 360.0
        assert h["DATE-OBS"] == twin.t_start[i].isot and twin.timing_error_s[i] == 0.0
    assert all(p.p1 == 0.0 and p.p2 == 0.0 for p in twin.poses) and twin.cfg.decentering_corner_px == 0.0


# --------------------------------------------------------------------------- tiltmeter

def _reading(sx, sy, alpha_deg, t, zero, noise):
    a = math.radians(alpha_deg)
    R = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    return np.diag([sx, sy]) @ R @ np.asarray(t) + np.asarray(zero) + np.asarray(noise)


def test_tiltmeter_scale_and_axes(twin):
    """reading = diag(sx, sy)·R(α)·(tx, ty) + zero + noise, the noise from the default twin; the
    meter's x axis is cos α·ux + sin α·uy (checked on the poses directly)."""
    sx, sy, alpha = 1.03, 0.96, 7.0
    sim = SessionSimulator(twin.cfg.replace(tilt_scale_x=sx, tilt_scale_y=sy, tilt_axes_angle_deg=alpha))
    cfg = sim.cfg
    assert np.array_equal(sim.tilt_noise_arcsec, twin.tilt_noise_arcsec)
    zero = (cfg.tilt_zero_x_arcsec, cfg.tilt_zero_y_arcsec)
    a = math.radians(alpha)
    for i in range(sim.n):
        g, g0 = sim.frame_geometry(i), twin.frame_geometry(i)
        t = (g0["tilt_true_x_arcsec"], g0["tilt_true_y_arcsec"])
        assert (g["tilt_true_x_arcsec"], g["tilt_true_y_arcsec"]) == t  # image-axis tilt unchanged
        noise = (g0["tilt_x_arcsec"] - t[0] - zero[0], g0["tilt_y_arcsec"] - t[1] - zero[1])
        want = _reading(sx, sy, alpha, t, zero, noise)
        assert g["tilt_x_arcsec"] == pytest.approx(want[0], abs=1e-12)
        assert g["tilt_y_arcsec"] == pytest.approx(want[1], abs=1e-12)
        assert sim.header(i)["TILTX"] == pytest.approx(want[0], abs=1e-12)
        assert abs(g["tilt_x_arcsec"] - g0["tilt_x_arcsec"]) > 0.01  # the error is real
        p = sim.poses[i]
        d = p.axis - sim.U
        meter_x = math.cos(a) * p.ux + math.sin(a) * p.uy
        meter_y = -math.sin(a) * p.ux + math.cos(a) * p.uy
        assert g["tilt_meter_true_x_arcsec"] == pytest.approx(sx * float(d @ meter_x) / ARCSEC, abs=1e-9)
        assert g["tilt_meter_true_y_arcsec"] == pytest.approx(sy * float(d @ meter_y) / ARCSEC, abs=1e-9)


def test_tiltmeter_axes_turned_90_deg(twin):
    """α = 90°: the meter's x axis is image +y, so TILTX = sx·ty + zero_x, TILTY = −sy·tx + zero_y."""
    sx, sy = 1.1, 0.9
    sim = SessionSimulator(twin.cfg.replace(tilt_scale_x=sx, tilt_scale_y=sy, tilt_axes_angle_deg=90.0,
                                            tilt_noise_arcsec=0.0))
    zx, zy = sim.cfg.tilt_zero_x_arcsec, sim.cfg.tilt_zero_y_arcsec
    for i in range(sim.n):
        g = sim.frame_geometry(i)
        tx, ty = g["tilt_true_x_arcsec"], g["tilt_true_y_arcsec"]
        assert math.hypot(tx, ty) > 3.0
        assert g["tilt_x_arcsec"] == pytest.approx(sx * ty + zx, abs=1e-12)
        assert g["tilt_y_arcsec"] == pytest.approx(-sy * tx + zy, abs=1e-12)


# --------------------------------------------------------------------------- encoder

def test_encoder_eccentricity(twin):
    """ROTATANG − θ − noise = e·sin(θ − φ), the noise from the default twin; θ = φ + 90° gives +e."""
    e, phi = 12.0, 30.0
    sim = SessionSimulator(twin.cfg.replace(encoder_eccentricity_arcsec=e, encoder_eccentricity_phase_deg=phi))
    assert np.array_equal(sim.theta_deg, twin.theta_deg)
    noise = twin.rotatang_deg - twin.theta_deg
    ecc = sim.rotatang_deg - sim.theta_deg - noise
    want = e / 3600.0 * np.sin(np.radians(sim.theta_deg - phi))
    assert np.allclose(ecc, want, rtol=0, atol=1e-11)
    assert np.abs(want).max() > 0.9 * e / 3600.0
    k = ANGLES.index(120.0)  # θ − φ ≈ 90° (20" positioning error): sin ≈ 1 - 5e-9
    assert ecc[k] * 3600.0 == pytest.approx(e, abs=1e-6)
    assert sim.rotatang_deg[ANGLES.index(0.0)] - twin.rotatang_deg[ANGLES.index(0.0)] < 0  # sin(−30°) < 0
    for i in range(sim.n):
        assert sim.header(i)["ROTATANG"] == pytest.approx(sim.rotatang_deg[i] % 360.0, abs=1e-12)
        assert sim.encoder_eccentricity_deg[i] * 3600.0 == pytest.approx(want[i] * 3600.0, abs=1e-9)


# --------------------------------------------------------------------------- decentering

def _pose(p1=0.0, p2=0.0, k1=3.0):
    return CameraPose(optical=np.array([0.0, 0.0, 1.0]), ux=np.array([1.0, 0.0, 0.0]), uy=np.array([0.0, 1.0, 0.0]),
                      axis=np.array([0.0, 0.0, 1.0]), pp_x_px=500.25, pp_y_px=400.5, f_x_px=16000.0,
                      f_y_px=16500.0, k1=k1, p1=p1, p2=p2)


def _directions(X, Y):
    s = np.stack([X, Y, np.ones_like(X)], axis=-1)
    return s / np.linalg.norm(s, axis=-1, keepdims=True)


def test_decentering_projection_formula():
    """X' = X(1 + k1 r²) + 2 p1 X Y + p2 (r² + 2X²), Y' = Y(1 + k1 r²) + p1 (r² + 2Y²) + 2 p2 X Y;
    pixel = pp + f·(X', Y'); p1 = p2 = 0 is the old projection, bit for bit."""
    X = np.array([0.0, 0.02, -0.013, 0.025, 0.0, -0.021])
    Y = np.array([0.0, 0.0, 0.017, -0.022, 0.03, -0.009])
    s = _directions(X, Y)
    k1, p1, p2 = 3.0, 2e-3, -1.5e-3
    pose = _pose(p1, p2, k1)
    x, y = pose.project(s)
    Xs, Ys = s[:, 0] / s[:, 2], s[:, 1] / s[:, 2]  # = X, Y to 1e-17
    r2 = Xs ** 2 + Ys ** 2
    Xd = Xs * (1 + k1 * r2) + 2 * p1 * Xs * Ys + p2 * (r2 + 2 * Xs ** 2)
    Yd = Ys * (1 + k1 * r2) + p1 * (r2 + 2 * Ys ** 2) + 2 * p2 * Xs * Ys
    assert np.allclose(x, 500.25 + 16000.0 * Xd, rtol=0, atol=1e-9)
    assert np.allclose(y, 400.5 + 16500.0 * Yd, rtol=0, atol=1e-9)
    # known answers: nothing at the principal point; (X, 0) with p1 only moves along y by f_y·p1·X²
    x1, y1 = _pose(p1=p1, k1=0.0).project(_directions(np.array([0.0, 0.02]), np.array([0.0, 0.0])))
    assert x1[0] == 500.25 and y1[0] == 400.5
    assert x1[1] == pytest.approx(500.25 + 16000.0 * 0.02, abs=1e-9)
    assert y1[1] - 400.5 == pytest.approx(16500.0 * p1 * 0.02 ** 2, abs=1e-9)
    # p1 = p2 = 0: exactly the projection before decentering (pp + f·X·(1 + k1 r²))
    x0, y0 = _pose(k1=k1).project(s)
    d = s @ pose.optical
    Xo, Yo = (s @ pose.ux) / d, (s @ pose.uy) / d
    fac = 1.0 + k1 * (Xo * Xo + Yo * Yo)
    assert np.array_equal(x0, 500.25 + 16000.0 * Xo * fac) and np.array_equal(y0, 400.5 + 16500.0 * Yo * fac)
    dX, dY = decentering(Xs, Ys, p1, p2)
    assert np.allclose(x - x0, 16000.0 * dX, rtol=0, atol=1e-9) and np.allclose(y - y0, 16500.0 * dY, rtol=0, atol=1e-9)


def test_decentering_corner_value():
    """√5·|p|·r_c² · f at a corner of the square kaf16803 sensor (r_c² = 2·0.03072²)."""
    a = 4096 * 9.0 / 2e3 / 600.0
    f = 600.0e3 / 9.0
    for kw in (dict(distortion_p1=2e-5), dict(distortion_p2=2e-5), dict(distortion_p1=-2e-5)):
        c = SimConfig.preset("kaf16803", catalog="synthetic", **kw)
        assert c.decentering_corner_px == pytest.approx(math.sqrt(5) * 2e-5 * 2 * a * a * f, rel=1e-9)
    assert c.decentering_corner_px == pytest.approx(0.005627, abs=1e-6)


def test_decentering_moves_rendered_stars(twin):
    """A noise-free exposure without radial distortion and image motion: every truth star moves
    by f·(ΔX, ΔY) at its undistorted X = (x − pp) / f, Y = (y − pp) / f; the axis pixel too."""
    kw = dict(distortion_corner_px=0.0, image_motion_arcsec=0.0, exptime_s=0.0, noise_free=True, dtype="float32",
              rotation_angles_deg=(0.0, 120.0))
    p1, p2 = 8e-3, -6e-3  # large, to see it on the small preset (~0.9 px at a corner)
    sim0 = SessionSimulator(twin.cfg.replace(**kw), catalog=twin.catalog_stars)
    sim = SessionSimulator(twin.cfg.replace(**kw, distortion_p1=p1, distortion_p2=p2), catalog=twin.catalog_stars)
    assert sim.cfg.decentering_corner_px > 0.8
    for i in range(sim.n):
        p = sim.poses[i]
        _, t0 = sim0.render(i)
        _, t1 = sim.render(i)
        a = {c: (x, y) for c, x, y in zip(t0["stars"]["catalog_id"], t0["stars"]["x_px"], t0["stars"]["y_px"])}
        b = {c: (x, y) for c, x, y in zip(t1["stars"]["catalog_id"], t1["stars"]["x_px"], t1["stars"]["y_px"])}
        common = sorted(set(a) & set(b))
        assert len(common) > 30
        x0, y0 = np.array([a[c] for c in common]).T
        x1, y1 = np.array([b[c] for c in common]).T
        X, Y = (x0 - p.pp_x_px) / p.f_x_px, (y0 - p.pp_y_px) / p.f_y_px
        r2 = X * X + Y * Y
        ex = p.f_x_px * (2 * p1 * X * Y + p2 * (r2 + 2 * X * X))
        ey = p.f_y_px * (p1 * (r2 + 2 * Y * Y) + 2 * p2 * X * Y)
        assert np.abs(x1 - x0 - ex).max() < 1e-5 and np.abs(y1 - y0 - ey).max() < 1e-5
        assert np.hypot(ex, ey).max() > 0.3
        g0, g1 = sim0.frame_geometry(i), sim.frame_geometry(i)
        X, Y = (g0["axis_x_px"] - p.pp_x_px) / p.f_x_px, (g0["axis_y_px"] - p.pp_y_px) / p.f_y_px
        dX, dY = decentering(X, Y, p1, p2)
        assert g1["axis_x_px"] - g0["axis_x_px"] == pytest.approx(p.f_x_px * dX, abs=1e-8)
        assert g1["axis_y_px"] - g0["axis_y_px"] == pytest.approx(p.f_y_px * dY, abs=1e-8)


# --------------------------------------------------------------------------- clock

def test_clock_offset(twin):
    """DATE-OBS − true start = offset (jitter 0) exactly to the ms; with jitter: offset + the same
    jitter draw as without offset; the true epochs and the stars do not move."""
    off = 2.5
    sim = SessionSimulator(twin.cfg.replace(clock_offset_s=off), catalog=twin.catalog_stars)
    for i in range(sim.n):
        assert sim.t_start[i] == twin.t_start[i]
        h = sim.header(i)
        assert _seconds(h["DATE-OBS"], twin.t_start[i].isot) == pytest.approx(off, abs=1e-6)
        assert sim.timing_error_s[i] == off
    jit = SessionSimulator(twin.cfg.replace(clock_offset_s=-1.25, timing_jitter_s=0.2), catalog=twin.catalog_stars)
    jit0 = SessionSimulator(twin.cfg.replace(timing_jitter_s=0.2), catalog=twin.catalog_stars)
    assert np.array_equal(jit.timing_error_drawn_s, jit0.timing_error_drawn_s)
    for i in range(jit.n):
        dt = _seconds(jit.header(i)["DATE-OBS"], jit.t_start[i].isot)
        assert dt == pytest.approx(jit.timing_error_s[i], abs=1e-6)
        assert abs(dt - (-1.25 + jit.timing_error_drawn_s[i])) <= 0.0005 + 1e-9
    nf = dict(noise_free=True, dtype="float32", exptime_s=0.0, rotation_angles_deg=(0.0,))
    _, t0 = SessionSimulator(twin.cfg.replace(**nf), catalog=twin.catalog_stars).render(0)
    _, t1 = SessionSimulator(twin.cfg.replace(**nf, clock_offset_s=off), catalog=twin.catalog_stars).render(0)
    assert t1["stars"] == t0["stars"] and t1["t_start_utc"] == t0["t_start_utc"]
    assert t1["timing_error_s"] == off and _seconds(t1["t_start_header_utc"], t1["t_start_utc"]) == pytest.approx(off)


# --------------------------------------------------------------------------- validation, CLI, truth

@pytest.mark.parametrize("name, value", [
    ("tilt_scale_x", 0.0), ("tilt_scale_y", -1.0), ("tilt_scale_x", float("nan")), ("tilt_scale_y", float("inf")),
    ("tilt_axes_angle_deg", float("nan")), ("encoder_eccentricity_arcsec", float("inf")),
    ("encoder_eccentricity_phase_deg", float("nan")), ("distortion_p1", float("nan")),
    ("distortion_p2", float("-inf")), ("distortion_p1", 0.5), ("clock_offset_s", float("nan")),
    ("clock_offset_s", 1e5),
])
def test_bad_instrument_values_one_line_error(name, value):
    with pytest.raises(DzcError, match=name) as exc:
        small(**{name: value})
    assert "\n" not in str(exc.value) and str(exc.value).startswith(f"simulation option {name} = ")


NEW = dict(tilt_scale_x=1.02, tilt_scale_y=0.99, tilt_axes_angle_deg=1.5, encoder_eccentricity_arcsec=5.0,
           encoder_eccentricity_phase_deg=-40.0, distortion_p1=2e-4, distortion_p2=-1e-4, clock_offset_s=0.3)


def test_cli_set_and_truth(tmp_path):
    """--set takes every new field (floats); truth.json records them, the derived values and the
    per-frame tilt/encoder terms; the FITS header carries the offset DATE-OBS."""
    from astropy.io import fits
    from dzc.cli import build_parser, main
    from dzc.cli.simulate import config_from_args

    sets = [a for k, v in NEW.items() for a in ("--set", f"{k}={v}")]
    cfg = config_from_args(build_parser().parse_args(["simulate", "x", "--preset", "small", *sets]))
    assert all(getattr(cfg, k) == v and isinstance(getattr(cfg, k), float) for k, v in NEW.items())
    out = tmp_path / "s"
    rc = main(["-q", "simulate", str(out), "--preset", "small", "--catalog", "synthetic", "--scheme", "90",
               "--noise-free", "--exptime", "0", "--set", "faint_mag_max=9", *sets])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    assert {k: truth["config"][k] for k in NEW} == NEW
    assert truth["derived"]["decentering_corner_px"] == pytest.approx(cfg.decentering_corner_px)
    assert "tilt_axes_angle_deg" in truth["derived"]["instrument_model"]
    ft = truth["frames"][0]
    h = fits.getheader(out / "frame_000.fits")
    assert h["DATE-OBS"] == ft["t_start_header_utc"] == "2025-10-15T14:00:00.300" and ft["timing_error_s"] == 0.3
    ecc = 5.0 * math.sin(math.radians(ft["rotation_deg"] + 40.0))
    assert ft["encoder_eccentricity_error_arcsec"] == pytest.approx(ecc, abs=1e-9)
    mx, my = cfg.tilt_meter_arcsec(ft["tilt_true_x_arcsec"], ft["tilt_true_y_arcsec"])
    assert (ft["tilt_meter_true_x_arcsec"], ft["tilt_meter_true_y_arcsec"]) == pytest.approx((mx, my), abs=1e-12)
    assert h["TILTX"] == pytest.approx(ft["tilt_x_arcsec"], abs=1e-9)
