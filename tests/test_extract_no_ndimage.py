"""dzc.extract without scipy.ndimage: the exact replacements of ``ndimage.label`` (the saturated area
through a pixel) and ``ndimage.binary_dilation`` (3 x 3 per window), and a light ``import dzc.extract``."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage

from dzc import extract as E


def _area_ref(arr, sat, yc, xc, r_max=512):
    """The ndimage implementation of ``_saturated_area`` (before it was replaced)."""
    H, W = arr.shape
    R = 12
    while True:
        y0, x0 = max(0, yc - R), max(0, xc - R)
        y1, x1 = min(H, yc + R + 1), min(W, xc + R + 1)
        lab, _ = ndimage.label(arr[y0:y1, x0:x1] >= sat, structure=np.ones((3, 3), bool))
        ly, lx = yc - y0, xc - x0
        sub = lab[max(0, ly - 1): ly + 2, max(0, lx - 1): lx + 2]
        ids = sub[sub > 0]
        if ids.size == 0:
            return np.array([yc]), np.array([xc])
        py, px = np.nonzero(lab == ids[0])
        touches = ((py.min() == 0 and y0 > 0) or (px.min() == 0 and x0 > 0)
                   or (py.max() == y1 - y0 - 1 and y1 < H) or (px.max() == x1 - x0 - 1 and x1 < W))
        if not touches or R >= r_max:
            return py + y0, px + x0
        R *= 2


@pytest.mark.parametrize("dtype", [np.uint16, np.float32])
@pytest.mark.parametrize("density", [0.05, 0.3, 0.55])
def test_saturated_area_matches_ndimage(dtype, density):
    rng = np.random.default_rng(int(density * 100))
    H, W = 90, 130
    for trial in range(8):
        arr = rng.integers(0, 1000, (H, W)).astype(dtype)
        hot = rng.random((H, W)) < density
        arr[hot] = 4000
        if dtype == np.float32:
            arr[rng.random((H, W)) < 0.02] = np.nan
        if trial % 4 == 0:   # a long bleed (the cut-out grows) through the frame's edge
            c = int(rng.integers(0, W))
            arr[:, c] = 4000
        for yc, xc in zip(rng.integers(0, H, 5), rng.integers(0, W, 5)):
            for yy, xx in ((yc, xc), (0, xc), (H - 1, xc), (yc, 0), (yc, W - 1), (0, 0), (H - 1, W - 1)):
                for r_max in (512, 24):
                    out = E._saturated_area(arr, 3999.5, int(yy), int(xx), r_max)
                    ref = _area_ref(arr, 3999.5, int(yy), int(xx), r_max)
                    for a, b in zip(out, ref):
                        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_dilate3x3_matches_ndimage():
    rng = np.random.default_rng(1)
    for shape in [(7, 9, 9), (3, 1, 1), (2, 1, 5), (5, 13, 13), (0, 9, 9)]:
        for p in (0.02, 0.2, 0.7):
            m = rng.random(shape) < p
            ref = ndimage.binary_dilation(m, structure=np.ones((1, 3, 3), bool))
            out = E._dilate3x3(m)
            assert out.dtype == bool and np.array_equal(out, ref)


def test_import_does_not_load_ndimage_or_spatial():
    code = "import sys, dzc.extract; print(sorted(m for m in ('scipy.ndimage', 'scipy.spatial') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_extract_with_saturated_stars_and_hot_pixels_needs_no_ndimage():
    """The ordinary path (saturated stars, a bleed, hot pixels, no empty background cell)."""
    code = r"""
import sys, math
import numpy as np
from dzc.extract import extract, FLAG_SATURATED
rng = np.random.default_rng(0)
H, W = 256, 256
yy, xx = np.mgrid[0:H, 0:W]
img = np.full((H, W), 1000.0)
for x, y, f in [(60.3, 70.6, 4e6), (180.2, 40.7, 3e5), (120.5, 200.1, 2e4), (30.7, 220.2, 8e3), (200.1, 150.4, 1e6)]:
    img += f / (2 * math.pi * 1.3**2) * np.exp(-((xx - x)**2 + (yy - y)**2) / (2 * 1.3**2))
img[40:110, 60] = 1e6   # a bleed
img = rng.poisson(img.clip(0, 1e7) * 2) / 2 + rng.normal(0, 4, (H, W))
img[rng.integers(0, H, 30), rng.integers(0, W, 30)] = 65535   # saturated hot pixels
img[rng.integers(0, H, 30), rng.integers(0, W, 30)] += 3000   # warm ones
s = extract(np.clip(np.round(img), 0, 65535).astype(np.uint16))
assert (s["flags"] & FLAG_SATURATED).any() and s.size >= 3, s
print("ndimage" if "scipy.ndimage" in sys.modules else "none")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "none"
