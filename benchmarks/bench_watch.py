"""`dzc watch` latency: from a frame's taking to its result, per frame, on a 16 × 4096² session.

    .venv/bin/python benchmarks/bench_watch.py [--dir DIR] [--interval 3] [--check]

Copies the frames of the realistic KAF-16803 session of bench_solve.py (simulated into DIR when
missing) one by one into an empty folder that `dzc.watch.watch` (the library under `dzc watch`)
polls every 0.1 s, a frame every ``--interval`` seconds as a camera would (~20 s in the field), and
prints for each frame the seconds from its taking (complete on disk and unchanged over two polls)
until its stars were measured and identified and, when it completed an opposite pair, the
solution rewritten.  The watch runs in this process with the default settings of `dzc watch`
(the instrument's cached defect map), after one solve that loaded the kernels as a running
`dzc watch` has by its second frame.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

from dzc.simulate import SimConfig, simulate_session
from dzc.watch import watch

from _claims import add_check_args, check

CLAIMS = {
    # issue 19: each 4096² frame solved before the next arrives, within half a second
    "latency, frame without a new pair, median [s]": ("<=", 0.5, "timing"),
    "latency, frame that completes a pair, median [s]": ("<=", 0.5, "timing"),
    "solutions": ("==", 8),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default="/tmp/dzc-bench-solve")
    ap.add_argument("--interval", type=float, default=3.0, help="seconds between two frames (default 3)")
    add_check_args(ap)
    args = ap.parse_args()
    src = Path(args.dir) / "kaf16803" / "realistic"
    if not (src / "truth.json").exists():
        simulate_session(src, SimConfig.preset("kaf16803", seed=22), overwrite=True)
    frames = sorted(src.glob("*.fits"))
    live = Path(tempfile.mkdtemp(prefix="dzc-bench-watch-"))
    from dzc.solve import SolveSettings, solve_sessions

    solve_sessions([frames[0], frames[4]], SolveSettings(defects="cache"))   # kernels loaded, as after a first pair
    rows = []
    done = threading.Event()

    def on_processed(path, latency_s, solved):
        rows.append((path.name, latency_s, solved))
        if len(rows) == len(frames):
            done.set()

    def camera():
        for p in frames:
            tmp = live / (p.name + ".part")
            shutil.copy(p, tmp)
            tmp.rename(live / p.name)
            time.sleep(args.interval)

    t = threading.Thread(target=camera, daemon=True)
    t.start()
    updates = []
    summary = watch(live, poll_s=0.1, idle_s=args.interval * 3 + 30, on_update=updates.append,
                    on_processed=on_processed, max_frames=len(frames), learn_defects=False)
    t.join()
    res = json.loads((live / "result.json").read_text())
    shutil.rmtree(live, ignore_errors=True)
    print(f"\n## dzc watch, 16 frames of 4096 x 4096 px, one every {args.interval:g} s (poll 0.1 s)\n")
    print("| frame | new pair | latency [s] |")
    print("|---|---|---|")
    for name, lat, solved in rows:
        print(f"| {name} | {'yes' if solved else ''} | {lat:.2f} |")
    plain = sorted(lat for _, lat, s in rows if not s)
    paired = sorted(lat for _, lat, s in rows if s)
    med = lambda v: v[len(v) // 2] if v else math.nan   # noqa: E731
    print(f"\nmedian latency: {med(plain):.2f} s without a new pair ({len(plain)} frames), "
          f"{med(paired):.2f} s with one ({len(paired)} frames; max {max(paired, default=math.nan):.2f} s); "
          f"{len(updates)} solutions, the last ξ {res.get('xi_arcsec', math.nan):+.3f}\" "
          f"± {res['sigma_latitude_arcsec']:.3f}\" ({summary.reason})")
    figs = [("latency, frame without a new pair, median [s]", med(plain)),
            ("latency, frame that completes a pair, median [s]", med(paired)), ("solutions", len(updates))]
    return check(args, CLAIMS, figs)


if __name__ == "__main__":
    sys.exit(main())
