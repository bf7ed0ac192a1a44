"""Shared test set-up.

The suite is independent of the machine's state: it runs with its own empty cache
(``DZC_CACHE_DIR``: the default catalogue store, the blind index, defect maps) and its own home
folder (astropy's and matplotlib's configuration), made fresh for each run in a temporary folder
and shared by the xdist workers (they inherit the environment of the controller, which sets it
before they start).  So a fresh machine and a developer's machine run the same suite.  The
default catalogue is built once before the tests (a few seconds), so its one-time notice never
lands in a test's captured stderr; the blind index (about 20 s) is built by the first test that
needs it, under a file lock.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_OWNER = "DZC_TEST_PRIVATE_ROOT"


def pytest_configure(config):
    if os.environ.get(_OWNER):           # an xdist worker: the controller has set it up
        return
    root = Path(tempfile.mkdtemp(prefix="dzc-tests-"))
    for sub in ("cache", "home", "home/.config/matplotlib"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    os.environ[_OWNER] = str(root)
    os.environ["DZC_CACHE_DIR"] = str(root / "cache")
    os.environ["HOME"] = str(root / "home")
    os.environ["MPLCONFIGDIR"] = str(root / "home/.config/matplotlib")
    os.environ.pop("XDG_CACHE_HOME", None)
    os.environ.pop("XDG_CONFIG_HOME", None)
    config._dzc_private_root = root
    from dzc.catalog import build_default_store

    build_default_store()


#: the test files that take longest (minutes on 2 cores), started first so that the two xdist
#: workers (``--dist loadfile``: a file stays on one worker) share them instead of one worker
#: finishing the longest file alone at the end
SLOW_FILES = ("test_statistics.py", "test_calibrate.py", "test_honest.py", "test_claims.py", "test_defects.py",
              "test_batch.py", "test_report.py", "test_station_db.py", "test_solve.py", "test_extract.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: k for k, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda it: rank.get(Path(str(it.fspath)).name, len(SLOW_FILES)))


def pytest_unconfigure(config):
    root = getattr(config, "_dzc_private_root", None)
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(autouse=True)
def _private_instrument_defect_maps(tmp_path_factory, monkeypatch):
    """Each test keeps its instruments' defect maps to itself: solves in ``auto`` mode write the
    instrument's map (docs/extract.md), and simulated sessions of one preset are one instrument,
    so tests running side by side would otherwise hand each other their maps."""
    monkeypatch.setenv("DZC_DEFECTS_DIR", str(tmp_path_factory.mktemp("defect-maps")))


# --------------------------------------------------------------------------------------------
# rendered sessions shared by the test files (each xdist worker renders a fixture once, on first
# use).  They are read-only: a test that edits frames copies them to its tmp_path first.
# --------------------------------------------------------------------------------------------
#: a noise-free small-preset session: what is left is the software's own error
CLEAN = dict(noise_free=True, image_motion_arcsec=0.0, axis_wobble_arcsec=0.0, tilt_noise_arcsec=0.0,
             distortion_corner_px=0.0, faint_mag_max=10.0)
#: frames of the clouded-over stars in :func:`cloudy_sessions` (0-based indices)
CLOUDY = (2, 5)


@pytest.fixture(scope="session")
def clean_session(tmp_path_factory):
    """(folder, truth) of a noise-free small-preset cycle of 16 frames (seed 11, ξ 3″, η −4″)."""
    from dzc.simulate import SimConfig, simulate_session

    d = tmp_path_factory.mktemp("clean")
    return d, simulate_session(d, SimConfig.preset("small", seed=11, **CLEAN))


@pytest.fixture(scope="session")
def typical_session(tmp_path_factory):
    """(folder, truth) of a realistic small-preset cycle with the typical detector defects
    (seed 21, ξ 3″, η −4″)."""
    from dzc.simulate import SimConfig, simulate_session

    d = tmp_path_factory.mktemp("typical")
    return d, simulate_session(d, SimConfig.preset("small", seed=21, defects="typical", xi_arcsec=3.0, eta_arcsec=-4.0))


@pytest.fixture(scope="session")
def one_pair_files(typical_session):
    """The two frames of one opposite pair of :func:`typical_session` (0° + 180° of the way back)."""
    d, _ = typical_session
    return [str(d / "frame_011.fits"), str(d / "frame_015.fits")]


@pytest.fixture(scope="session")
def cloudy_sessions(tmp_path_factory):
    """(clear folder, cloudy folder): one cycle of 8 frames (seed 123, stars to G = 12) rendered
    twice, the second with the frames :data:`CLOUDY` clouded over."""
    from dzc.simulate import SimConfig, simulate_session

    cfg = SimConfig.preset("small", seed=123, scheme="cycle8", faint_mag_max=12.0)
    clear = tmp_path_factory.mktemp("clear")
    cloudy = tmp_path_factory.mktemp("cloudy")
    simulate_session(clear, cfg)
    simulate_session(cloudy, cfg.replace(clouds=CLOUDY))
    return clear, cloudy
