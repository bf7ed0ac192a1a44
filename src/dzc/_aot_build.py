"""Build the ahead-of-time compiled kernels (:mod:`dzc._aot`): ``python -m dzc.warmup`` runs
:func:`build` after compiling the JIT kernels.

Exports every signature the JIT dispatchers hold after the warm-up (the types the solve path
uses), compiled from their Python source by numba.pycc for a generic x86-64 CPU.  pycc ignores
the decorators' options, so ``nogil`` (the solve's worker threads run the kernels side by side)
and ``error_model`` are passed on to its compiler here.  The module is built in a temporary folder
and moved into the package; the manifest, written last, makes it current."""
from __future__ import annotations

import tempfile
import time
import warnings
from pathlib import Path

from ._io import atomic_write_bytes, write_json_atomic


def _spec(t) -> str:
    from numba import types

    if isinstance(t, types.Array):
        return f"array:{t.dtype}:{t.ndim}:{t.layout}:{'rw' if t.mutable else 'ro'}"
    return str(t)


def build(verbose: bool = True) -> int:
    """Build the module; returns the number of exported signatures (0: nothing to build)."""
    t0 = time.perf_counter()
    from . import _aot, _extract_kernels, _identify_kernels, _plate_kernels
    from ._kernels import NAMES

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # pycc's pending-deprecation warning
        import numba
        import numba.pycc.compiler as pc
        from numba.pycc import CC
    options: dict = {}
    original = pc.compile_extra

    def compile_extra(typingctx, targetctx, func, args, return_type, flags, locals, **kw):
        opts = options.get(func, {})
        flags.release_gil = bool(opts.get("nogil", False))
        if "error_model" in opts:
            flags.error_model = opts["error_model"]
        return original(typingctx, targetctx, func, args, return_type, flags, locals, **kw)

    exports: dict[str, list] = {}
    with tempfile.TemporaryDirectory(prefix="dzc-aot-") as tmp:
        cc = CC(_aot.MODULE)
        cc.output_dir = tmp
        cc.verbose = False
        for mod, names in ((_extract_kernels, NAMES), (_identify_kernels, ("_match_ref_triangles",)),
                           (_plate_kernels, ("fit_once",))):
            for name in names:
                d = getattr(mod, name)
                options[d.py_func] = dict(d.targetoptions)
                entries = []
                for k, cres in enumerate(d.overloads.values()):
                    export = f"{name}__{k}"
                    cc.export(export, cres.signature)(d.py_func)
                    entries.append([export, [_spec(a) for a in cres.signature.args], str(cres.signature.return_type)])
                if entries:
                    exports[name] = entries
        n = sum(map(len, exports.values()))
        if not n:
            return 0
        pc.compile_extra = compile_extra
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cc.compile()
        finally:
            pc.compile_extra = original
        built = next(Path(tmp).glob(f"{_aot.MODULE}*"))
        _aot.MANIFEST.unlink(missing_ok=True)        # not current while the module is replaced
        dest = atomic_write_bytes(_aot._HERE / built.name, built.read_bytes())
    man = {"stamp": _aot.source_stamp(), "numba": numba.__version__, "target_cpu": "generic", "exports": exports}
    write_json_atomic(_aot.MANIFEST, man)
    if verbose:
        print(f"dzc: kernels compiled ahead of time in {time.perf_counter() - t0:.1f} s ({n} signatures, "
              f"{dest.name})")
    return n
