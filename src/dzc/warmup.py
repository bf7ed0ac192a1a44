"""Compile dzc's numba kernels into their cache, once, before the first solve.

    python -m dzc.warmup        # `make venv` runs it after installing

The hot loops of extraction, identification and the plate fit are numba functions compiled on first use and
cached next to the package's sources (``dzc/__pycache__``, or ``$NUMBA_CACHE_DIR``).  Compiling
them costs one to two minutes of CPU, which a fresh installation would otherwise spend inside its
first ``dzc solve`` (README, "The whole solution").  This module runs each kernel on small synthetic frames (16-bit and float, with stars, a saturated
star, hot pixels and a defect map), so the first real solve only loads them from the cache.
The simulator's kernels (``dzc simulate``, ``make demo``, the test suite) are compiled too,
by rendering one small frame with the typical detector defects; those of blind identification
still compile when first used.  Then the solve path's kernels are compiled ahead of time into an
extension module (:mod:`dzc._aot`: a process then imports no numba; ``DZC_AOT=0`` skips it).
"""
from __future__ import annotations

import sys
import time

import numpy as np


def _synthetic_frames(n: int = 5, size: int = 256, seed: int = 0):
    """``n`` 16-bit frames with ~60 Gaussian stars (one saturated), hot pixels at fixed places."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    hot = rng.integers(0, size, (2, 12))
    frames = []
    for k in range(n):
        img = rng.normal(1000.0, 12.0, (size, size))
        for _ in range(60):
            y, x = rng.uniform(8, size - 8, 2)
            img += rng.uniform(500, 20000) * np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * 1.3 ** 2))
        c = 0.4 * size + 0.3
        img += 400000.0 * np.exp(-((yy - c) ** 2 + (xx - c - 20.3) ** 2) / (2 * 1.6 ** 2))   # saturated
        img[hot[0], hot[1]] = 60000.0
        frames.append(np.clip(img, 0, 65535).astype(np.uint16))
    return frames


def compile_kernels(verbose: bool = False, size: int = 256) -> float:
    """Run every common kernel once (compiling or loading it) on ``size``² frames; returns the
    seconds it took."""
    from .defects import build_defect_map, frame_outliers
    from .extract import background_cells, extract
    from .geometry import gnomonic_inverse, unit_from_lonlat_deg
    from .identify import identify
    from .plate import fit_plate

    t0 = time.perf_counter()
    frames = _synthetic_frames(size=size)
    outs = [frame_outliers(f) for f in frames]
    frame_outliers(frames[0].astype(np.float32))
    dmap = build_defect_map(outs)
    calibrated = dmap.apply(frames[0])                      # float32, defect pixels NaN (as in a solve)
    raw = outs[0].background_raw                             # (the solve's grid after the map)
    extract(calibrated, measure_max=40, background=background_cells(
        calibrated, raw.cell, before=raw, changed=dmap.changed_cells(raw.cell, raw.step)))
    for data in (calibrated, frames[0]):
        extract(data, measure_max=40)
        stars = extract(data)
    # identification: the image stars themselves as the references (a similarity apart)
    scale = 5e-5
    xy = np.c_[stars["x_px"], stars["y_px"]]
    centre = np.array([size / 2.0, size / 2.0])
    zen = unit_from_lonlat_deg(10.0, 50.0)
    refs = gnomonic_inverse((xy - centre) * scale, zen)
    identify(xy, stars["flux"], refs, -2.5 * np.log10(np.maximum(stars["flux"], 1.0)), center_dir=zen,
             scale_rad_per_px=scale, center_px=centre, max_offset_rad=0.01, shape=(size, size))
    for model in ("similarity", "affine", "affine+radial"):   # the plate fit's kernel (one signature)
        fit_plate(xy, refs, weights=np.ones(len(xy)), model=model, shape=(size, size))
    dt = time.perf_counter() - t0
    if verbose:
        print(f"dzc: numba kernels compiled or loaded from their cache in {dt:.1f} s")
    return dt


def compile_simulator(verbose: bool = False) -> float:
    """Render one small frame with the typical defects (the simulator's kernels); the seconds."""
    from .simulate import SimConfig, render_frame

    t0 = time.perf_counter()
    render_frame(SimConfig.preset("small", n_frames=1, defects="typical", seed=1))
    dt = time.perf_counter() - t0
    if verbose:
        print(f"dzc: the simulator's kernels compiled or loaded from their cache in {dt:.1f} s")
    return dt


def build_ahead_of_time(verbose: bool = False) -> int:
    """Compile the solve path's kernels ahead of time (:mod:`dzc._aot`), after :func:`compile_kernels`
    ran them through the JIT; returns the signatures built, 0 when that failed (the JIT is then used)."""
    from . import _aot

    if not _aot.enabled():
        return 0
    try:
        from ._aot_build import build

        return build(verbose=verbose)
    except Exception as exc:   # no compiler, no numba.pycc, a read-only installation: the JIT works as before
        print(f"dzc: kernels not compiled ahead of time ({type(exc).__name__}: {exc}); the JIT kernels are used",
              file=sys.stderr)
        return 0


def compile_sources(verbose: bool = False) -> int:
    """Byte-compile dzc's own modules into their ``__pycache__`` (what ``pip install`` does for a
    regular installation; an editable one, or an environment with ``PYTHONDONTWRITEBYTECODE``,
    would otherwise compile ~35,000 lines of source again in every ``dzc`` process: 0.12 s of
    each ``dzc solve`` on this project's machine, issue 19).  Python reads them even where it
    writes none, and ignores one whose source has changed since.  Returns the files compiled."""
    import compileall
    from pathlib import Path

    root = Path(__file__).parent
    n = sum(1 for _ in root.rglob("*.py"))
    ok = compileall.compile_dir(str(root), quiet=1, workers=1)
    if verbose:
        print(f"dzc: {n} source files byte-compiled{'' if ok else ' (some could not be)'}")
    return n


def main() -> int:
    import os

    from . import _aot

    aot = _aot.enabled()
    compile_sources(verbose=True)
    os.environ["DZC_AOT"] = "0"   # this run uses the JIT dispatchers: their signatures are what is built
    compile_kernels(verbose=True)
    compile_simulator(verbose=True)
    if aot:
        os.environ.pop("DZC_AOT")
        build_ahead_of_time(verbose=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
