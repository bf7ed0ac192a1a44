"""Shared test set-up."""
import pytest


@pytest.fixture(autouse=True)
def _private_instrument_defect_maps(tmp_path_factory, monkeypatch):
    """Each test keeps its instruments' defect maps to itself: solves in ``auto`` mode write the
    instrument's map (docs/extract.md), and simulated sessions of one preset are one instrument,
    so tests running side by side would otherwise hand each other their maps."""
    monkeypatch.setenv("DZC_DEFECTS_DIR", str(tmp_path_factory.mktemp("defect-maps")))
