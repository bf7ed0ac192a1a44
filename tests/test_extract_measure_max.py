"""``extract(..., measure_max=N)``: only the brightest candidates are measured, with exactly the
numbers of the full extraction (synthetic frame rendered here: many stars, close pairs,
saturated stars, hot pixels)."""
from __future__ import annotations

import numpy as np
import pytest

from dzc.errors import FrameError
from dzc.extract import FLAG_BLENDED, FLAG_SATURATED, extract

from test_extract import star


@pytest.fixture(scope="module")
def crowded():
    """A 512 x 512 frame of ~700 stars (fluxes from a power law), some close pairs, 6 saturated
    stars and 40 hot pixels."""
    rng = np.random.default_rng(11)
    H = W = 512
    img = np.full((H, W), 800.0)
    n = 700
    xs, ys = rng.uniform(4, W - 5, n), rng.uniform(4, H - 5, n)
    flux = 300.0 * (1.0 - rng.uniform(0, 1, n)) ** (-1.0 / 0.7)     # many faint, few bright
    flux = np.minimum(flux, 3e5)
    for x, y, f in zip(xs, ys, flux):
        star(img, x, y, f)
    for x, y in rng.uniform(20, W - 20, (25, 2)):        # close pairs (blends)
        star(img, x, y, 20000.0)
        star(img, x + 4.5, y + 1.0, 9000.0)
    for x, y in rng.uniform(20, W - 20, (6, 2)):         # saturated
        star(img, x, y, 2e6)
    img = rng.poisson(img * 2.0) / 2.0 + rng.normal(0, 4.0, img.shape)
    hy, hx = rng.integers(5, H - 5, 40), rng.integers(5, W - 5, 40)
    img[hy, hx] += rng.uniform(500, 60000, 40)            # hot pixels
    return np.clip(np.round(img), 0, 65535).astype(np.uint16)


def _rows_by_xy(stars):
    return {(float(r["x_px"]), float(r["y_px"])): r.tobytes() for r in stars}


@pytest.mark.parametrize("N", [60, 200])
def test_measure_max_subset_with_identical_rows(crowded, N):
    full, info_full = extract(crowded, return_info=True)
    cut, info = extract(crowded, measure_max=N, return_info=True)
    assert info_full.n_unmeasured == 0 and info_full.n_candidates == info.n_candidates
    assert info.n_candidates > 2 * N and info.n_unmeasured > 0
    assert info.n_candidates - info.n_unmeasured >= N
    assert (cut["flags"] & FLAG_SATURATED).any() and (cut["flags"] & FLAG_BLENDED).any()
    # every star returned is a star of the full extraction, row for row (matched by x, y)
    full_rows = _rows_by_xy(full)
    for r in cut:
        assert full_rows.get((float(r["x_px"]), float(r["y_px"]))) == r.tobytes()
    assert cut.size < full.size
    assert np.all(np.diff(cut["flux"]) <= 0)
    # the brightest stars of the full list (by flux, the last 10 % before the cut excluded) are all
    # there -- the PSF-like ones: an unresolved pair fitted as one wide Gaussian has more flux than
    # its detection box holds, and ranks lower by box sum than by flux
    cut_xy = set(_rows_by_xy(cut))
    top = full[: int(0.9 * N)]
    top = top[top["fwhm_px"] < 1.1 * np.median(full["fwhm_px"])]
    assert top.size > 0.6 * int(0.9 * N)
    missing = [r for r in top if (float(r["x_px"]), float(r["y_px"])) not in cut_xy]
    assert not missing


def test_measure_max_at_or_above_the_candidates_is_the_full_extraction(crowded):
    full, info_full = extract(crowded, return_info=True)
    same, info = extract(crowded, measure_max=info_full.n_candidates, return_info=True)
    assert same.tobytes() == full.tobytes() and info.n_unmeasured == 0
    assert extract(crowded, measure_max=10**9).tobytes() == full.tobytes()


def test_measure_max_zero_and_bad_values(crowded):
    stars, info = extract(crowded, measure_max=0, return_info=True)
    # nothing ranked within the limit: only the saturated stars (settled together) and their blend partners
    assert info.n_unmeasured > 0
    assert stars.size <= 20 and np.all(stars["flags"] & FLAG_SATURATED | stars["flags"] & FLAG_BLENDED)
    with pytest.raises(FrameError, match="measure_max"):
        extract(crowded, measure_max=-1)
