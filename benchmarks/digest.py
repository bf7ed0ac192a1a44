"""Every number dzc computes on fixed inputs, to compare before and after a change that should
change no result (a refactor, issue 16).

Solves a fixed set of sessions (simulated with fixed seeds, and the independent sessions in
``../shared/independent-sessions`` when present), extracts the stars of some of their frames and
writes every number of the results, flattened to ``key: value`` lines, to a JSON file.  With
``--compare OLD.json`` it prints each value that differs from OLD (exactly, or beyond ``--rtol``)
and exits 1 when any does.  Run times, paths and versions are left out.

    python benchmarks/digest.py --out before.json                   # ~3 min on 2 cores
    ... change the code ...
    python benchmarks/digest.py --out after.json --compare before.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
INDEPENDENT = HERE.parent.parent / "shared" / "independent-sessions"

#: (name, dzc simulate arguments); each rendered once into the cache folder
SESSIONS = {
    "small-clean": ["--preset", "small", "--seed", "11", "--lat", "52.38", "--xi", "3", "--eta", "-4"],
    "small-harsh": ["--preset", "small", "--seed", "12", "--defects", "harsh", "--lat", "-34.3", "--xi", "-7", "--eta", "2"],
    "small-clouds": ["--preset", "small", "--seed", "13", "--clouds", "2", "--lat", "47.4", "--xi", "5", "--eta", "5"],
    "small-pairs": ["--preset", "small", "--seed", "14", "--scheme", "pairs", "--frames", "8", "--lat", "69.7"],
    "small-32": ["--preset", "small", "--seed", "15", "--frames", "32", "--defects", "typical", "--timing-jitter", "0.05"],
    "kaf-typical": ["--preset", "kaf16803", "--seed", "16", "--defects", "typical", "--lat", "56.9", "--xi", "-2", "--eta", "9"],
}
#: left out of the digest: what changes from run to run or machine to machine
_SKIP = re.compile(r"(^|\.)(timing|timings|timing_s|elapsed_s|duration_s|[a-z_]*time_s|software_version|version|path|"
                   r"created_utc|processed_utc|cache[a-z_]*|host|python|argv|command)(\.|$)")


def flatten(obj, prefix: str = "", out: dict | None = None) -> dict:
    out = {} if out is None else out
    if isinstance(obj, dict):
        for k, v in obj.items():
            flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(obj, (list, tuple)):
        for k, v in enumerate(obj):
            flatten(v, f"{prefix}[{k}]", out)
    elif isinstance(obj, np.ndarray):
        flatten(obj.tolist(), prefix, out)
    elif isinstance(obj, (np.floating, np.integer, np.bool_)):
        out[prefix] = obj.item()
    else:
        out[prefix] = obj
    return out


def _keep(key: str) -> bool:
    return not _SKIP.search(re.sub(r"\[\d+\]", "", key))


def render(cache: Path) -> dict[str, Path]:
    from dzc.cli import main as dzc_main

    paths = {}
    for name, args in SESSIONS.items():
        out = cache / name
        if not (out / "truth.json").exists():
            code = dzc_main(["simulate", str(out), "--overwrite", *args])
            if code:
                raise SystemExit(f"dzc simulate {name} failed ({code})")
        paths[name] = out
    if INDEPENDENT.is_dir():
        for d in sorted(INDEPENDENT.iterdir()):
            if d.is_dir() and list(d.glob("*.fits")):
                paths[f"independent-{d.name}"] = d
    return paths


def digest(paths: dict[str, Path]) -> dict:
    from dzc.extract import extract
    from dzc.frames import read_frame
    from dzc.solve import solve_session, solve_sessions

    flat: dict = {}
    for name, path in paths.items():
        t0 = time.perf_counter()
        try:
            res = [r.to_dict() for r in solve_sessions(path, workers=1)]
        except Exception as exc:  # a refusal is a result too
            res = {"refused": f"{type(exc).__name__}: {exc}"}
        flatten(res, f"{name}.solve", flat)
        frames = sorted(p for p in path.iterdir() if p.name.endswith(".fits"))
        if name == "small-clean":      # one pair on its own, and a subset of three pairs
            for tag, files in (("one-pair", [frames[0], frames[4]]),
                               ("three-pairs", [frames[k] for k in (0, 4, 1, 5, 2, 6)])):
                try:
                    r = solve_session([str(f) for f in files], workers=1).to_dict()
                except Exception as exc:
                    r = {"refused": f"{type(exc).__name__}: {exc}"}
                flatten(r, f"{name}.{tag}", flat)
        for f in frames[:2]:
            _, data = read_frame(f)
            stars, info = extract(data, return_info=True)
            cols = {c: np.asarray(stars[c]) for c in stars.dtype.names}
            flat[f"{name}.extract.{f.name}.n"] = int(len(stars))
            for c, v in cols.items():
                flat[f"{name}.extract.{f.name}.{c}.sha1"] = hashlib.sha1(np.ascontiguousarray(v).tobytes()).hexdigest()
            flatten(info._asdict(), f"{name}.extract.{f.name}.info", flat)
        print(f"  {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return {k: v for k, v in flat.items() if _keep(k)}


def compare(new: dict, old: dict, rtol: float) -> list[str]:
    diffs = []
    for k in sorted(set(new) | set(old)):
        if k not in old:
            diffs.append(f"new key     {k} = {new[k]!r}")
        elif k not in new:
            diffs.append(f"missing key {k} (was {old[k]!r})")
        else:
            a, b = new[k], old[k]
            if isinstance(a, float) and isinstance(b, float):
                if a == b or (math.isnan(a) and math.isnan(b)):
                    continue
                if rtol and abs(a - b) <= rtol * max(abs(a), abs(b)):
                    continue
                diffs.append(f"differs     {k}: {b!r} -> {a!r} ({(a - b):+.3g})")
            elif a != b:
                diffs.append(f"differs     {k}: {b!r} -> {a!r}")
    return diffs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="write the digest here (JSON)")
    ap.add_argument("--compare", help="an earlier digest: print what differs, exit 1 if anything does")
    ap.add_argument("--rtol", type=float, default=0.0, help="relative tolerance for floats (default 0: exact)")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "dzc-digest-sessions"),
                    help="folder for the rendered sessions (kept between runs)")
    args = ap.parse_args(argv)
    os.environ.setdefault("DZC_DEFECTS_DIR", str(Path(args.cache) / f"defects-{os.getpid()}"))
    t0 = time.perf_counter()
    flat = digest(render(Path(args.cache)))
    Path(args.out).write_text(json.dumps(flat, indent=0, sort_keys=True, default=str))
    print(f"{len(flat)} values in {args.out} ({time.perf_counter() - t0:.0f} s)")
    if args.compare:
        diffs = compare(json.loads(json.dumps(flat, default=str)), json.loads(Path(args.compare).read_text()), args.rtol)
        for d in diffs[:200]:
            print(d)
        print(f"{len(diffs)} of {len(flat)} values differ from {args.compare}" if diffs else
              f"all {len(flat)} values as in {args.compare}")
        return 1 if diffs else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
