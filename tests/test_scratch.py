"""The solve's reused work arrays (dzc._scratch, issue 19): reused only inside a pool's
``active()`` and per thread, never handed to other callers."""
import threading

import numpy as np

from dzc import _scratch
from dzc.extract import extract
from dzc.frames import read_frame_data


def test_outside_a_pool_every_array_is_new():
    a = _scratch.empty("pixels", (4, 5), np.float32)
    b = _scratch.empty("pixels", (4, 5), np.float32)
    assert a is not b and not np.shares_memory(a, b)


def test_inside_a_pool_a_role_reuses_its_buffer_per_thread():
    pool = _scratch.Pool()
    with pool.active():
        a = _scratch.empty("pixels", (4, 5), np.float32)
        assert _scratch.empty("pixels", (4, 5), np.float32) is a
        assert _scratch.empty("other", (4, 5), np.float32) is not a          # another role
        assert _scratch.empty("pixels", (4, 6), np.float32) is not a         # another shape
        assert _scratch.empty("pixels", (4, 6), np.uint16).dtype == np.uint16
        got = []
        t = threading.Thread(target=lambda: got.append(_scratch.empty("pixels", (4, 5), np.float32)))
        t.start(), t.join()
        assert got[0] is not a      # another thread: not active there, and never this thread's buffer
    assert _scratch.empty("pixels", (4, 5), np.float32) is not a   # the pool is inactive again


def test_active_pools_nest_and_restore():
    outer, inner = _scratch.Pool(), _scratch.Pool()
    with outer.active():
        a = _scratch.empty("r", (3,), float)
        with inner.active():
            assert _scratch.empty("r", (3,), float) is not a
        assert _scratch.empty("r", (3,), float) is a


def test_reading_and_extracting_in_a_pool_give_the_same_numbers(tmp_path):
    from astropy.io import fits

    rng = np.random.default_rng(3)
    img = rng.poisson(200.0, (96, 128)).astype(np.float64)
    yy, xx = np.mgrid[:96, :128]
    for y0, x0 in ((30.3, 40.7), (60.1, 90.4), (20.5, 100.2)):
        img += 5000.0 * np.exp(-((yy - y0) ** 2 + (xx - x0) ** 2) / (2 * 1.5**2))
    path = tmp_path / "f.fits"
    fits.PrimaryHDU(np.clip(img, 0, 65535).astype(np.uint16)).writeto(path)   # BZERO 32768: the uint16 path
    ref = extract(read_frame_data(path).astype(np.float32))
    pool = _scratch.Pool()
    with pool.active():
        data = read_frame_data(path)
        again = read_frame_data(path)
        assert again is data        # the same buffer, filled again
        got = extract(data.astype(np.float32))
    assert len(ref) == len(got) == 3
    for name in ref.dtype.names:
        assert np.array_equal(ref[name], got[name], equal_nan=ref[name].dtype.kind == "f"), name
