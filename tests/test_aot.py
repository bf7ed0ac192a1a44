"""The ahead-of-time compiled kernels (dzc._aot): the same numbers as numba's JIT bit for bit, no
numba in a solve, and the JIT whenever the compiled module is missing, stale or not built for the
arguments given."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from dzc import _aot

CURRENT = _aot.enabled() and _aot.loaded()[0] is not None
needs_module = pytest.mark.skipif(not CURRENT, reason="no current ahead-of-time module (python -m dzc.warmup builds it)")

#: extraction, defect candidates and identification of the warm-up's synthetic frames, and plate
#: fits of the three models, printed as
#: a digest of every output array (run once with the compiled module, once with DZC_AOT=0)
_DIGEST = textwrap.dedent("""
    import hashlib, json, sys
    import numpy as np
    from dzc.warmup import _synthetic_frames
    from dzc.defects import build_defect_map, frame_outliers
    from dzc.extract import extract
    h = {}
    frames = _synthetic_frames(n=5, size=256, seed=3)
    outs = [frame_outliers(f) for f in frames]
    dm = build_defect_map(outs)
    for name, data in (("uint16", frames[0]), ("float32", dm.apply(frames[1])), ("all", frames[2])):
        s = extract(data) if name != "all" else extract(data, measure_max=30)
        h[name] = hashlib.sha256(np.ascontiguousarray(s).tobytes()).hexdigest()
    h["outliers"] = hashlib.sha256(b"".join(np.ascontiguousarray(getattr(o, k)).tobytes() for o in outs
                                            for k in ("index", "excess_adu", "column_offset_adu", "row_offset_adu"))).hexdigest()
    from dzc.geometry import gnomonic_inverse, unit_from_lonlat_deg
    from dzc.plate import fit_plate
    rng = np.random.default_rng(5)
    xy = rng.uniform(0.0, 256.0, (80, 2))
    d = xy - 127.5
    z = d * 5e-5 * (1.0 + 1e-6 * np.sum(d * d, axis=1))[:, None] + rng.normal(0.0, 1e-6, d.shape)
    dirs = gnomonic_inverse(z, unit_from_lonlat_deg(10.0, 50.0))
    for model in ("similarity", "affine", "affine+radial"):
        p = fit_plate(xy, dirs, weights=rng.uniform(0.5, 2.0, 80), model=model, shape=(256, 256))
        h[model] = hashlib.sha256(p.params.tobytes() + p.param_cov.tobytes()).hexdigest()
    print(json.dumps({"digest": h, "numba": "numba" in sys.modules}))
""")


def _run(env_aot: str) -> dict:
    env = dict(os.environ, DZC_AOT=env_aot)
    p = subprocess.run([sys.executable, "-c", _DIGEST], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


@needs_module
def test_compiled_kernels_give_the_jit_numbers_bit_for_bit_without_numba():
    aot, jit = _run("1"), _run("0")
    assert aot["digest"] == jit["digest"]
    assert not aot["numba"] and jit["numba"]


@needs_module
def test_arguments_not_built_for_go_to_the_jit():
    from dzc import _extract_kernels as J
    from dzc import _kernels as K

    rng = np.random.default_rng(1)
    data = rng.normal(1000.0, 10.0, (256, 320)).astype(np.float32)
    ro = data.copy()
    ro.flags.writeable = False
    wide = np.zeros((256, 640), np.float32)
    wide[:, ::2] = data
    strided = wide[:, ::2]                       # not C-contiguous: the compiled code would misread it
    ref = J.background_grid(data, 32, 2)
    assert np.isfinite(ref[0]).all()
    for arr in (ro, strided):
        assert _aot.arg_spec(arr) not in {tuple(e[1])[0] for e in _aot.loaded()[1]["background_grid"]}
        got = K.background_grid(arr, 32, 2)
        for a, b in zip(got, ref):
            assert np.array_equal(a, b, equal_nan=True)


def test_a_stale_or_disabled_module_is_not_used(monkeypatch):
    from dzc import _extract_kernels as J

    monkeypatch.setattr(_aot, "_state", {})
    monkeypatch.setattr(_aot, "source_stamp", lambda: "another source")
    assert _aot.loaded() == (None, None)
    assert _aot.kernels("dzc._extract_kernels", ["detect"])["detect"] is J.detect
    monkeypatch.setattr(_aot, "_state", {})
    monkeypatch.setenv("DZC_AOT", "0")
    assert _aot.loaded() == (None, None)


def test_stamp_covers_the_kernel_sources():
    for name in _aot.SOURCES:
        assert (_aot._HERE / name).is_file()
    assert len(_aot.source_stamp()) == 64
