"""The coverage benchmark's split of an error into what the simulator drew and dzc's own part
(``benchmarks/bench_coverage.py --recompute … --draws``): its pairing of a session's frames and
its arithmetic."""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
bench = pytest.importorskip("bench_coverage")


@pytest.mark.parametrize("scenario", ["realistic", "timing"])
def test_pair_frames_are_the_pairs_dzc_finds(scenario):
    from dzc.frames import find_opposite_pairs
    from dzc.simulate import SessionSimulator

    sim = SessionSimulator(bench.session_config(scenario, 9239))
    t_s = (sim.t_mid - sim.t_mid[0]).sec
    pairs = sorted(find_opposite_pairs(list(sim.rotatang_deg), list(t_s)), key=lambda ij: t_s[ij[0]])
    assert len(pairs) == 16
    assert [tuple(p) for p in pairs] == [bench.pair_frames(k) for k in range(16)]


def _records(scenario, seed, own_arcsec, rng):
    """Records of a 16-pair session whose errors are the drawn part plus ``own_arcsec`` noise."""
    from dzc.simulate import SessionSimulator

    cfg = bench.session_config(scenario, seed)
    sim = SessionSimulator(cfg)
    m, clock = sim.motion_en_arcsec, sim.timing_error_s
    c = math.cos(math.radians(cfg.lat_deg))
    recs = []
    for n in bench.PAIR_COUNTS:
        for g in range(16 // n):
            fr = [f for k in range(g * n, (g + 1) * n) for f in bench.pair_frames(k)]
            own = rng.normal(0, own_arcsec, 2) / math.sqrt(n)
            recs.append({"scenario": scenario, "seed": seed, "n": n, "pairs_used": n,
                         "err_lat": -m[fr, 1].mean() + own[0],
                         "err_lon": -m[fr, 0].mean() - bench.SIDEREAL_ARCSEC_PER_S * c * clock[fr].mean() + own[1]})
    return recs


def test_draws_table_finds_the_own_part():
    rng = np.random.default_rng(5)
    recs = [r for seed in range(9000, 9012) for r in _records("timing", seed, 0.03, rng)]
    rows = {ln.split()[1]: ln for ln in bench.draws_table(recs).splitlines()[1:]}
    one = rows["1"].split("|")
    own_lat, own_lon = float(one[0].split()[-1]), float(one[1].split()[-1])
    assert 0.025 < own_lat < 0.035 and 0.025 < own_lon < 0.035       # 0.03″ per pair, 192 values
    corr_lon = float(one[1].split()[-2])
    assert corr_lon > 0.99                                             # the clock's 0.7″ dominates
    # a session that lost a pair (the pairing is then unknown) is left out
    recs2 = [dict(r, pairs_used=15) if r["n"] == 16 else r for r in _records("realistic", 9100, 0.03, rng)]
    assert "realistic" not in bench.draws_table(recs2)


def test_a_session_recorded_twice_is_left_out():
    rng = np.random.default_rng(6)
    recs = _records("realistic", 9101, 0.03, rng)
    assert "realistic" in bench.draws_table(recs)
    assert "realistic" not in bench.draws_table(recs + _records("realistic", 9101, 0.03, rng))


def test_draws_needs_recorded_runs(capsys):
    with pytest.raises(SystemExit) as exc:
        bench.main(["--draws"])
    assert exc.value.code == 2 and "--recompute" in capsys.readouterr().err
