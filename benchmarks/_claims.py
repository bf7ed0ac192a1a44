"""The benchmarks' ``--check``: compare a script's figures with the README's (its CLAIMS dict).

A claim is ``figure: (op, target)`` or ``figure: (op, target, "timing")``, op one of <=, <, >=, ==.
``check`` prints one line per figure measured (``CHECK OK: …`` / ``CHECK FAILED: …``; timing
claims ``CHECK SKIPPED`` with ``--no-timing``) and returns the exit status: 1 when one misses.
A figure that could not be measured (NaN, None) misses.
"""
from __future__ import annotations

import math
import operator

OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, "==": operator.eq}


def add_check_args(ap) -> None:
    ap.add_argument("--check", action="store_true",
                    help="compare the figures with the README's (CLAIMS); exit 1 when one misses")
    ap.add_argument("--no-timing", action="store_true", help="with --check: skip the timing claims")


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def check(args, claims: dict, figures) -> int:
    """figures: (figure, value) or (figure, value, row) tuples, figure a key of claims."""
    if not args.check:
        return 0
    print()
    n = {"OK": 0, "FAILED": 0, "SKIPPED": 0}
    for fig, value, *row in figures:
        op, target, *kind = claims[fig]
        value = math.nan if value is None else value
        value = value.item() if hasattr(value, "item") else value   # numpy scalars
        label = f"{row[0]}: {fig}" if row else fig
        if kind and args.no_timing:
            status = "SKIPPED"
            print(f"CHECK SKIPPED: {label}: timing (--no-timing)")
        else:
            ok = OPS[op](value, target)   # NaN: False
            status = "OK" if ok else "FAILED"
            print(f"CHECK {status}: {label}: {_fmt(value)} (target {op} {_fmt(target)})")
        n[status] += 1
    print(f"CHECKED: {n['OK']} met, {n['FAILED']} missed, {n['SKIPPED']} skipped (timing)")
    return 1 if n["FAILED"] else 0
