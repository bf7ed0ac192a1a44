"""Wrong headers, glitches and turned images on a session dzc did not render (issue 13).

    .venv/bin/python benchmarks/bench_hostile.py [--session DIR] [--workdir DIR] [--only NAME,…] [--check]

Each case rewrites the frames of an independent session (default
``../shared/independent-sessions/metsahovi-defects``, whose ``truth.json`` gives Φ, Λ) in one
way, solves it in this process (``dzc.solve.solve_session``) and prints one row: refused (the
first words of the one-line error) or the errors ΔΦ, ΔΛ·cos Φ against the truth, σ, the errors
in σ, the pairs used and the warnings that name the case.  The rule it checks: **a refusal, or
a result within 3σ** — or, where no check can tell (a tilt that stays the same), a warning that
says how far off Φ, Λ could be.

The cases:

* ``tilt-*``: TILTX/TILTY reversed in both signs, turned ±90°, one axis reversed, swapped, a
  zero drifting 0.1″ a frame, one frame 10″ off;
* ``rot-*``: one frame's ROTATANG 45° (or 5.5°) off, every frame's stuck at 0°, two frames' values swapped;
* ``clock-*``: one frame 1 s late, the second half of the frames 0.2 s late;
* ``time-obs``: DATE-OBS with the date alone and the time of day in TIME-OBS;
* ``image-*``: the pixels mirrored or turned (TILTX/TILTY rewritten along the new image axes,
  as the frame contract defines them): the same sky, so Φ, Λ must not move (to 0.005″);
* ``missing-frame``: one frame left out (its partner is named).

``--check`` prints ``CHECK OK:`` or one ``CHECK FAILED:`` line per case and exits 1 when a case gives a result beyond 3σ without a warning that bounds it, or
an ``image-*`` case moves Φ or Λ by more than 0.005″ from the untouched session.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_SESSION = HERE.parent.parent / "shared" / "independent-sessions" / "metsahovi-defects"


def _set(key, fn):
    def edit(h, k):
        h[key] = fn(h[key], k)
    return edit


def _tilt(fn):
    def edit(h, k):
        h["TILTX"], h["TILTY"] = fn(h["TILTX"], h["TILTY"])
    return edit


def _frames(ks, edit):
    def sel(h, k):
        if k in ks:
            edit(h, k)
    return sel


def _late(seconds):
    from astropy.time import Time, TimeDelta

    return _set("DATE-OBS", lambda v, k: (Time(v, scale="utc") + TimeDelta(seconds, format="sec")).isot)


def _date_time(h, k):
    v = h["DATE-OBS"]
    h["DATE-OBS"], h["TIME-OBS"] = v[:10], v[11:]


#: name -> (header edit(h, frame index), pixel transform or None, tilt rewrite for the transform)
IMAGE = {"fliplr": (lambda a: a[:, ::-1], lambda x, y: (-x, y)),
         "flipud": (lambda a: a[::-1, :], lambda x, y: (x, -y)),
         "rot180": (lambda a: a[::-1, ::-1], lambda x, y: (-x, -y)),
         "transpose": (lambda a: a.T, lambda x, y: (y, x)),
         "rot90": (lambda a: np.rot90(a), lambda x, y: (y, -x))}

CASES = {
    "baseline": None,
    "tilt-reversed": _tilt(lambda x, y: (-x, -y)),
    "tilt-turned+90": _tilt(lambda x, y: (-y, x)),
    "tilt-turned-90": _tilt(lambda x, y: (y, -x)),
    "tilt-x-reversed": _tilt(lambda x, y: (-x, y)),
    "tilt-swapped": _tilt(lambda x, y: (y, x)),
    "tilt-zero-drift": lambda h, k: h.__setitem__("TILTX", h["TILTX"] + 0.1 * k),
    "tilt-one-frame+10": _frames({1}, _set("TILTX", lambda v, k: v + 10.0)),
    "rot-one-frame+45": _frames({1}, _set("ROTATANG", lambda v, k: (v + 45.0) % 360.0)),
    "rot-one-frame+5.5": _frames({1}, _set("ROTATANG", lambda v, k: (v + 5.5) % 360.0)),
    "rot-stuck": _set("ROTATANG", lambda v, k: 0.0),
    "rot-two-swapped": lambda h, k: h.__setitem__("ROTATANG", {1: 90.0, 2: 45.0}[k]) if k in (1, 2) else None,
    "clock-one-frame+1s": _frames({1}, _late(1.0)),
    "clock-step+0.2s": _frames(set(range(8, 16)), _late(0.2)),
    "time-obs": _date_time,
    "missing-frame": "missing",
    **{f"image-{n}": ("image", n) for n in IMAGE},
}


def _write_case(src: Path, dst: Path, case) -> None:
    from astropy.io import fits

    dst.mkdir(parents=True)
    files = sorted(src.glob("*.fits"))
    for k, f in enumerate(files):
        if case == "missing" and k == 5:
            continue
        with fits.open(f) as hdul:
            hdu = hdul[0] if hdul[0].header.get("NAXIS", 0) else hdul[1]
            h = hdu.header.copy()
            data = hdu.data
            if isinstance(case, tuple):
                pix, tilt = IMAGE[case[1]]
                data = np.ascontiguousarray(pix(data))
                h["TILTX"], h["TILTY"] = tilt(h["TILTX"], h["TILTY"])
                for key in ("NAXIS1", "NAXIS2"):
                    h.remove(key, ignore_missing=True)
            elif callable(case):
                case(h, k)
            fits.PrimaryHDU(data, h).writeto(dst / f.name)


def _named(case_name: str, warnings: list[str]) -> list[str]:
    """The warnings that say what the case did (the unchecked-tilt warning shows in every case of
    a session whose tilt stays the same: only where the case is about the tilt)."""
    keys = ("could not be checked", "ROTATANG", "opposite frame", "rejected as outliers", "longitudes step",
            "not reported", "scatter differently")
    out = []
    for w in warnings:
        if "could not be checked" in w and not case_name.startswith("tilt-"):
            continue
        if any(k in w for k in keys):
            out.append(w)
    return out


def run(session: Path, workdir: Path, only: list[str] | None) -> list[dict]:
    from dzc.errors import DzcError
    from dzc.solve import solve_session

    truth = json.loads((session / "truth.json").read_text())
    c = math.cos(math.radians(truth["astronomical_latitude_deg"]))
    rows = []
    for name, case in CASES.items():
        if only and name not in only and name != "baseline":
            continue
        d = workdir / name
        if case is None:
            d = session
        else:
            shutil.rmtree(d, ignore_errors=True)
            _write_case(session, d, case)
        t0 = time.perf_counter()
        try:
            r = solve_session(d).to_dict()
        except DzcError as exc:
            rows.append({"case": name, "refused": exc.message, "s": time.perf_counter() - t0})
            continue
        dlat = (r["astronomical_latitude_deg"] - truth["astronomical_latitude_deg"]) * 3600.0
        dlon = ((r["astronomical_longitude_deg"] - truth["astronomical_longitude_deg"] + 180) % 360 - 180) * 3600.0 * c
        rows.append({"case": name, "dlat": dlat, "dlon": dlon, "sig_lat": r["sigma_latitude_arcsec"],
                     "sig_lon": r["sigma_longitude_arcsec"], "pairs": f"{r['pairs_used']}/{len(r['pairs'])}",
                     "checked": r["tilt"]["check"]["checked"], "warnings": _named(name, r["warnings"]),
                     "s": time.perf_counter() - t0})
    return rows


def _bound(w: str) -> float | None:
    """The 'up to X″ off' of the unchecked-tilt warning."""
    import re

    m = re.search(r"up to ([0-9.]+)″ off", w)
    return float(m.group(1)) if m else None


def check(rows: list[dict]) -> list[str]:
    bad = []
    base = next(r for r in rows if r["case"] == "baseline")
    for r in rows:
        if "refused" in r:
            continue
        z = max(abs(r["dlat"]) / r["sig_lat"], abs(r["dlon"]) / r["sig_lon"])
        if z > 3.0:
            bounds = [b for b in map(_bound, r["warnings"]) if b is not None]
            if not bounds or max(abs(r["dlat"]), abs(r["dlon"])) > max(bounds) + 0.1:
                bad.append(f"{r['case']}: {z:.1f}σ off without a warning that bounds it")
        if r["case"].startswith("image-"):
            for k in ("dlat", "dlon"):
                if abs(r[k] - base[k]) > 0.005:
                    bad.append(f"{r['case']}: {k} moved {r[k] - base[k]:+.4f}″ from the untouched session")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--session", type=Path, default=DEFAULT_SESSION)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--only", default="", help="comma-separated case names (the baseline always runs)")
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--no-timing", action="store_true", help="(no timing figures here; accepted as the other benchmarks do)")
    args = ap.parse_args(argv)
    if not (args.session / "truth.json").is_file():
        print(f"bench_hostile: {args.session}: no truth.json (an independent session folder is needed)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        rows = run(args.session, args.workdir or Path(tmp), [s for s in args.only.split(",") if s])
    print(f"session {args.session.name}: errors against truth.json (ΔΛ as arc), σ, errors in σ\n")
    print("| case | result | ΔΦ, ΔΛ·cos Φ | σ Φ, Λ | err/σ | pairs | warnings naming it |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "refused" in r:
            print(f"| {r['case']} | refused | | | | | {r['refused'][:140]} |")
            continue
        w = "; ".join(x[:110] + ("…" if len(x) > 110 else "") for x in r["warnings"]) or "—"
        print(f"| {r['case']} | solved | {r['dlat']:+.3f}″, {r['dlon']:+.3f}″ | {r['sig_lat']:.3f}″, {r['sig_lon']:.3f}″ | "
              f"{r['dlat'] / r['sig_lat']:+.1f}, {r['dlon'] / r['sig_lon']:+.1f} | {r['pairs']} | {w} |")
    if args.check:
        bad = check(rows)
        for b in bad:
            print("CHECK FAILED:", b)
        if not bad:
            print(f"CHECK OK: all {len(rows)} cases refused, within 3σ or bounded by their warning; the turned images "
                  "within 0.005″")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
