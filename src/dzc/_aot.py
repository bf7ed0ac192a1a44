"""Ahead-of-time compiled kernels: the numba loops of extraction, identification and the plate fit as a plain
extension module, so that a ``dzc`` process need not import numba and load ~70 cached kernels
(~1.5 s of every ``dzc solve``; README, "The whole solution").

``python -m dzc.warmup`` (run by ``make venv``) builds ``dzc/_kernels_aot*.so`` with numba.pycc
from the JIT kernels' own Python source (:mod:`dzc._aot_build`) and writes beside it
``_kernels_aot.json``: the exported functions with the exact argument types each was compiled
for, and a stamp (SHA-256 of the kernel sources, numpy's major version, the machine).  At import,
:func:`kernels` gives each kernel name a small dispatcher over the module's exports when the stamp
matches the sources; a call whose arguments are not exactly of a built signature (another dtype,
a strided or read-only array: the compiled code does no checks of its own) goes to numba's JIT
dispatcher instead, imported then.  Without a current module — not built, sources changed,
another machine, ``DZC_AOT=0`` — every kernel is the JIT dispatcher, as before.  The numbers are
the same bit for bit either way (``tests/test_aot.py``): pycc compiles the same source with the
same LLVM, for a generic x86-64 target, without fast-math.
"""
from __future__ import annotations

import hashlib
import importlib
import json
import os
import platform
from pathlib import Path

import numpy as np

_HERE = Path(__file__).parent
#: the sources the compiled module is made of (their hash is the stamp)
SOURCES = ("_extract_kernels.py", "_extract_consts.py", "_identify_kernels.py", "_plate_kernels.py")
MODULE = "_kernels_aot"
MANIFEST = _HERE / f"{MODULE}.json"
_SCALARS = {bool: "bool", int: "int64", float: "float64"}
_state: dict = {}


def source_stamp() -> str:
    """The stamp a current module was built with: the kernel sources, numpy's major version, the machine."""
    h = hashlib.sha256()
    for name in SOURCES:
        h.update(name.encode() + b"\0" + (_HERE / name).read_bytes())
    h.update(f"numpy {np.__version__.split('.')[0]}; {platform.machine()}".encode())
    return h.hexdigest()


def enabled() -> bool:
    return os.environ.get("DZC_AOT", "1") != "0"


def loaded():
    """``(module, exports)`` of the compiled kernels, or ``(None, None)`` when there is no current one."""
    if "mod" not in _state:
        _state["mod"] = _state["exports"] = None
        if enabled():
            try:
                man = json.loads(MANIFEST.read_text())
                if man.get("stamp") == source_stamp():
                    _state["mod"] = importlib.import_module(f"dzc.{MODULE}")
                    _state["exports"] = man["exports"]
            except (OSError, ImportError, ValueError, KeyError):
                _state["mod"] = _state["exports"] = None
    return _state["mod"], _state["exports"]


#: arg_spec of arrays by (dtype, ndim, C-contiguous, writeable): formatting the dtype's name was
#: ~8 µs of every argument, ~0.7 ms of Python holding the GIL per frame's kernel calls
_ARRAY_SPECS: dict = {}


def arg_spec(x) -> str:
    """The type of argument ``x`` as the manifest spells an exported signature's argument."""
    if isinstance(x, np.ndarray):
        flags = x.flags
        key = (x.dtype, x.ndim, flags.c_contiguous, flags.writeable)
        spec = _ARRAY_SPECS.get(key)
        if spec is None:
            spec = _ARRAY_SPECS[key] = f"array:{x.dtype}:{x.ndim}:{'C' if key[2] else 'A'}:{'rw' if key[3] else 'ro'}"
        return spec
    if isinstance(x, np.generic):
        return "bool" if x.dtype == np.bool_ else str(x.dtype)
    return _SCALARS.get(type(x), type(x).__name__)


def kernels(jit_module: str, names) -> dict:
    """``name → callable`` for the kernels ``names`` of ``jit_module``: dispatchers over the
    compiled module when it is current, else the JIT dispatchers themselves."""
    mod, exports = loaded()
    if mod is None:
        jit = importlib.import_module(jit_module)
        return {n: getattr(jit, n) for n in names}
    return {n: _dispatcher(n, exports.get(n, []), mod, jit_module) for n in names}


def _dispatcher(name: str, entries, mod, jit_module: str):
    table = {tuple(args): getattr(mod, export) for export, args, _ in entries}

    def call(*args):
        fn = table.get(tuple(map(arg_spec, args)))
        if fn is None:   # not compiled ahead for exactly these types: numba's JIT (imported now)
            fn = getattr(importlib.import_module(jit_module), name)
        return fn(*args)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"{name} of {jit_module}: compiled ahead of time for {len(table)} signature(s), else the JIT."
    return call
