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
