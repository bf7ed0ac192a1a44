"""The README's figures are checks (issue 15): the fast subset of ``make check-claims``.

Each benchmark below runs as a subprocess with small arguments (few frames, seeds, one preset)
and ``--check --no-timing``: it compares its figures with the README's (the CLAIMS dict at the
top of the script) and exits 1, one ``CHECK FAILED:`` line per figure missed.  Timing claims are
left out (the machine is shared); ``make check-claims`` runs every benchmark in full, timings
included.  Only benchmarks whose README figures are met and that run in seconds are here.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# benchmark script and its small arguments ({tmp}: the test's own folder, no stale sessions)
FAST = {
    "identify": ["bench_identify.py", "--repeat", "1", "--frames", "2"],
    "fill": ["bench_fill.py", "--quick"],
    "catalog": ["bench_catalog.py"],
    "extract": ["bench_extract.py", "--quick", "--no-sep", "--no-speed"],
    "solve": ["bench_solve.py", "--preset", "small", "--repeat", "0", "--dir", "{tmp}"],
    "clouds": ["bench_clouds.py", "--seeds", "1", "--dir", "{tmp}"],
    # 4,000 trials per cell (the README's 10,000 took 176 s of the suite's 430 s beside the other
    # worker, close to this test's 280 s timeout on a slower machine; 4,000: 40 s idle).  The seed
    # is fixed, so the figures are the same on every run: the highest beyond-3σ rate is 0.9 %
    # (timing 120 ms, 1 pair; ±0.15 % from the trials' count).  With 400 trials a cell's rate was
    # ±0.35 % and a model at 0.5–0.7 % failed the 1 % check.  "unequal pairs" misses its 1.5 at 4
    # pairs (the README says so; tests/test_honest.py::test_honest_sigma_unequal_pairs holds it)
    "sigma_model": ["bench_sigma_model.py", "--trials", "4000", "--scenarios", "equal 0.18", "quiet 0.08", "noisy 0.5", "timing 80 ms",
                    "timing 120 ms", "anisotropic", "mild 1.5:1", "mild 2:1", "few stars"],
}


@pytest.mark.parametrize("name", list(FAST))
def test_benchmark_meets_the_readme(name, tmp_path):
    script, *args = FAST[name]
    cmd = [sys.executable, f"benchmarks/{script}", "--check", "--no-timing",
           *(a.format(tmp=tmp_path) for a in args)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=280)
    lines = p.stdout.splitlines()
    report = "\n".join([ln for ln in lines if ln.startswith("CHECK")] or lines[-30:] + p.stderr.splitlines()[-30:])
    assert p.returncode == 0, f"{' '.join(cmd)} exited {p.returncode}:\n{report}"
    assert any(ln.startswith("CHECK OK:") for ln in lines), report


def test_hostile_cases_on_the_independent_session():
    """benchmarks/bench_hostile.py --check: wrong headers, glitches and turned images on the
    independent defects session are refused, within 3σ, or bounded by their warning."""
    session = ROOT.parent / "shared" / "independent-sessions" / "metsahovi-defects"
    if not (session / "truth.json").is_file():
        pytest.skip("the independent sessions (shared/independent-sessions, beside the repository) are not here")
    cmd = [sys.executable, "benchmarks/bench_hostile.py", "--check", "--session", str(session)]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=280)
    lines = p.stdout.splitlines()
    report = "\n".join([ln for ln in lines if ln.startswith("CHECK")] or lines[-30:] + p.stderr.splitlines()[-30:])
    assert p.returncode == 0 and any(ln.startswith("CHECK OK:") for ln in lines), report
