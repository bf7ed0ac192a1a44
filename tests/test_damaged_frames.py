"""Damaged frames in a session (issue 14, part 4): a fuzz of one small simulated session.

Random frames of the session are corrupted in random ways (emptied, cut inside the header or
the pixels, bytes flipped or zeroed, junk appended, BITPIX changed, NaN blocks, float64
nonsense), and each variant is read (``read_session`` and every frame's pixels) or solved with
the CLI.  The contract: no traceback and never an internal error (exit 1); either a result
(exit 0) that lists every skipped frame in its warnings, or exactly one stderr line
``dzc: error: ...`` (exit 2); and no hang.
"""
import io
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from astropy.io import fits

from dzc.cli import main
from dzc.errors import DzcError
from dzc.frames import read_frame_data, read_session
from dzc.simulate import SimConfig, simulate_session

#: 8 frames of 256 x 256 px (the "small" field, 144 µm pixels): four opposite pairs, fast
SMALL = dict(seed=21, scheme="cycle8", nx=256, ny=256, pixel_size_x_um=144.0, pixel_size_y_um=144.0,
             psf_fwhm_arcsec=120.0, faint_mag_max=10.0)
#: without the blind identification a frame whose stars were scrambled is dropped at once
#: (the whole-sky index would take seconds per such frame)
SOLVE = ["--workers", "1", "--no-blind"]
OPS = ("empty", "cut_header", "cut_data", "flip_header", "ascii_header", "flip_data", "zero_region",
       "junk_tail", "bitpix", "nan_block", "all_nan", "float64_nonsense")
VARIANT_LIMIT_S = 30.0   # generous: a variant takes well under a second


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    simulate_session(d, SimConfig.preset("small", **SMALL))
    files = sorted(d.glob("*.fits"))
    assert len(files) == 8
    return d, files


def _rewrite(raw: bytes, data: np.ndarray, drop=("BZERO", "BSCALE")) -> bytes:
    h = fits.Header.fromstring(raw[:2880])
    for k in drop:
        h.remove(k, ignore_missing=True)
    buf = io.BytesIO()
    fits.PrimaryHDU(data, h).writeto(buf)
    return buf.getvalue()


def _pixels(raw: bytes) -> np.ndarray:
    return (np.frombuffer(raw[2880:2880 + 256 * 256 * 2], ">i2").astype(np.float32) + 32768.0).reshape(256, 256)


def corrupt(raw: bytes, op: str, rng: np.random.Generator) -> bytes:
    b = bytearray(raw)
    if op == "empty":
        return b""
    if op == "cut_header":
        return bytes(b[: int(rng.integers(1, 2880))])
    if op == "cut_data":
        return bytes(b[: int(rng.integers(2880, len(b)))])
    if op in ("flip_header", "ascii_header"):
        lo, hi = (0, 256) if op == "flip_header" else (32, 127)
        for _ in range(int(rng.integers(1, 20))):
            b[int(rng.integers(0, 2880))] = int(rng.integers(lo, hi))
        return bytes(b)
    if op == "flip_data":
        for _ in range(int(rng.integers(1, 5000))):
            b[int(rng.integers(2880, len(b)))] = int(rng.integers(0, 256))
        return bytes(b)
    if op == "zero_region":
        a = int(rng.integers(0, len(b)))
        n = int(rng.integers(1, len(b) - a + 1))
        b[a:a + n] = bytes(n)
        return bytes(b)
    if op == "junk_tail":
        return bytes(b) + rng.integers(0, 256, size=int(rng.integers(1, 6000)), dtype=np.uint8).tobytes()
    if op == "bitpix":
        i = bytes(b).index(b"BITPIX  =")
        b[i:i + 80] = f"BITPIX  = {int(rng.choice([8, 12, -16, 64, -64, -128, 0])):>20}".ljust(80).encode()
        return bytes(b)
    if op in ("nan_block", "all_nan"):
        d = _pixels(raw)
        if op == "all_nan":
            d[:] = np.nan
        else:
            y, x = rng.integers(0, 200, 2)
            d[y:y + int(rng.integers(20, 150)), x:x + int(rng.integers(20, 150))] = np.nan
        return _rewrite(raw, d)
    if op == "float64_nonsense":   # a 64-bit float frame of random bytes: NaN, inf, 1e300, denormals
        d = np.frombuffer(rng.integers(0, 256, size=256 * 256 * 8, dtype=np.uint8).tobytes(), ">f8").reshape(256, 256)
        return _rewrite(raw, d)
    raise ValueError(op)


def make_variant(clean, k: int, dest: Path) -> list[str]:
    """Variant ``k``: a copy of the clean session with 1 to 8 frames corrupted (the first one by
    ``OPS[k % len(OPS)]``, so that every kind is met); returns what was done."""
    src, files = clean
    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(src, dest)
    rng = np.random.default_rng(1400 + k)
    n = int(rng.integers(1, 9)) if rng.random() < 0.25 else int(rng.integers(1, 4))
    which = rng.choice(len(files), size=n, replace=False)
    done = []
    for j, idx in enumerate(which):
        op = OPS[k % len(OPS)] if j == 0 else str(rng.choice(OPS))
        (dest / files[idx].name).write_bytes(corrupt(files[idx].read_bytes(), op, rng))
        done.append(f"{files[idx].name}:{op}")
    return done


def _one_line_error(exc: DzcError):
    assert "\n" not in str(exc) and str(exc).strip(), str(exc)


def test_fuzz_reading(clean, tmp_path, capfd):
    """Most variants: the reading stage (headers, then every usable frame's pixels)."""
    outcomes = {"read": 0, "refused": 0, "skipped": 0, "pixels refused": 0}
    for k in range(48):
        d = tmp_path / f"v{k}"
        what = make_variant(clean, k, d)
        t0 = time.perf_counter()
        try:
            s = read_session(d, require_pairs=True, split=True)
        except DzcError as exc:
            _one_line_error(exc)
            outcomes["refused"] += 1
        else:
            outcomes["read"] += 1
            outcomes["skipped"] += len(s.skipped)
            assert len(s.frames) + len(s.skipped) == 8, what
            for p, why in s.skipped:
                assert f"{p.name}: skipped: {why}" in s.warnings and "\n" not in why, what
            for f in s.frames:
                try:
                    data = read_frame_data(f.path, f)
                except DzcError as exc:
                    _one_line_error(exc)
                    outcomes["pixels refused"] += 1
                else:
                    assert data.shape == (256, 256) and not np.isinf(data).any(), what
        assert time.perf_counter() - t0 < VARIANT_LIMIT_S, what
        shutil.rmtree(d)
        out, err = capfd.readouterr()
        assert err == "", (what, err)          # nothing from astropy on stderr
    assert outcomes["read"] > 20 and outcomes["skipped"] > 20, outcomes


def _solve(d: Path, capfd) -> tuple[int, list[str], dict | None]:
    out = d.parent / f"{d.name}-result.json"     # beside the session folder (the clean one is copied)
    out.unlink(missing_ok=True)
    rc = main(["-q", "solve", str(d), "-o", str(out)] + SOLVE)
    err = capfd.readouterr().err
    assert "Traceback" not in err, err
    return rc, err.splitlines(), (json.loads(out.read_text()) if out.exists() else None)


def test_fuzz_solve_cli(clean, tmp_path, capfd):
    """A few variants end to end through ``dzc solve``."""
    rc, lines, r = _solve(clean[0], capfd)
    assert rc == 0 and r["pairs_used"] == 4 and r["frames_dropped"] == 0
    rcs = []
    # one variant for most kinds of damage (k % 12 picks the first frame's), and two that leave no
    # pair: 33 (frames dropped at the pixels), 45 (frames skipped at the headers)
    for k in (0, 1, 2, 3, 4, 8, 9, 10, 11, 33, 45):
        d = tmp_path / f"v{k}"
        what = make_variant(clean, k, d)
        try:
            skipped = [p.name for p, _ in read_session(d, split=True).skipped]
        except DzcError:
            skipped = None
        t0 = time.perf_counter()
        rc, lines, r = _solve(d, capfd)
        assert time.perf_counter() - t0 < VARIANT_LIMIT_S, what
        assert rc in (0, 2), (what, rc, lines)                      # never 1 (internal error)
        if rc == 2:
            assert len(lines) == 1 and lines[0].startswith("dzc: error: "), (what, lines)
            assert r is None
        else:
            assert all(ln.startswith("warning: ") for ln in lines), (what, lines)
            for name in skipped:                                     # each skipped frame is in the result
                assert any(w.startswith(f"{name}: skipped: ") for w in r["warnings"]), (what, r["warnings"])
        rcs.append(rc)
        shutil.rmtree(d)
    assert rcs.count(0) >= 6 and rcs.count(2) >= 1, rcs


@pytest.mark.parametrize("how", ["empty", "cut_header"])
def test_issue_example_one_damaged_frame_is_skipped(clean, tmp_path, capfd, how):
    """Issue 14: 'dzc: error: e/frame_003.fits: not a readable FITS file (Empty or corrupt FITS
    file)' for an empty or header-truncated frame, with astropy's multi-line warning on stderr."""
    d = tmp_path / "e"
    shutil.copytree(clean[0], d)
    f = d / "frame_003.fits"
    f.write_bytes(b"" if how == "empty" else f.read_bytes()[:1000])
    rc, lines, r = _solve(d, capfd)
    assert rc == 0, lines
    assert all(ln.startswith("warning: ") for ln in lines), lines
    assert not any("astropy" in ln or ("2880" in ln and "skipped" not in ln) for ln in lines), lines
    note = [w for w in r["warnings"] if w.startswith("frame_003.fits: skipped: ")]
    assert len(note) == 1 and r["pairs_used"] == 3, r["warnings"]
    assert r["frames_dropped"] == 1 and [f["file"] for f in r["frames_skipped"]] == ["frame_003.fits"]
    assert r["frames_skipped"][0]["reason"] in note[0]


def test_every_frame_with_the_same_header_fault_refuses_with_it(clean, tmp_path, capfd):
    d = tmp_path / "s1"
    shutil.copytree(clean[0], d)
    for f in sorted(d.glob("*.fits")):
        with fits.open(f, mode="update") as hdul:
            hdul[0].header["DATE-OBS"] = "2025-10-15T16:00:00+02:00"     # local time with its offset
    rc, lines, r = _solve(d, capfd)
    assert rc == 2 and len(lines) == 1 and r is None
    assert lines[0].startswith(f"dzc: error: {d}: no usable frame: 8 of 8 frames skipped, all for the same reason: "
                               "header keyword DATE-OBS = '2025-10-15T16:00:00+02:00' has the UTC offset +02:00"), lines


def test_cli_stderr_is_one_line_in_a_real_process(clean, tmp_path):
    """The same through a real ``python -m dzc`` (astropy's logger writes to the process'
    stderr): every frame cut inside its header gives exactly one line, no astropy warning."""
    d = tmp_path / "s1"
    shutil.copytree(clean[0], d)
    for f in sorted(d.glob("*.fits")):
        f.write_bytes(f.read_bytes()[:1000])
    p = subprocess.run([sys.executable, "-m", "dzc", "-q", "solve", str(d), "-o", str(tmp_path / "r.json")] + SOLVE,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"dzc: error: {d}: no usable frame: 8 of 8 frames skipped"), lines
    assert "less than one FITS header block" in lines[0]
