# Two set-up commands: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: demo test bench check-claims clean venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,bench]'
	$(PY) -m dzc.warmup   # the numba kernels into their cache now, not in the first solve (README, "The whole solution")
	rm -f $(VENV)/.installed-*; touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dzc demo

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -q

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

# Every benchmark with its full arguments (the README's command lines) and --check: compares its
# figures with the README's (each script's CLAIMS).  Runs them all, then lists those that missed a
# figure and exits 1 (about 2 h 10 min on 2 cores, 45 min of it the coverage benchmark, 6 min the σ model
# with fitted axis pixels; not in CI; `make check-claims CLAIMS_FLAGS=--no-timing`
# leaves out the speed figures).  `make test` runs a fast subset (tests/test_claims.py).
CLAIMS_FLAGS ?=
check-claims: $(STAMP)
	@failed=""; for b in "bench_identify.py" "bench_fill.py" "bench_catalog.py" "bench_apparent.py" \
	    "bench_simulate.py" "bench_extract.py" "bench_blind.py" "bench_batch.py" "bench_solve.py" \
	    "bench_clouds.py --seeds 4" "bench_clouds.py --preset kaf16803 --seeds 2" \
	    "bench_clouds.py --cover 0.85 --seeds 3" "bench_accuracy.py" "bench_defects.py" \
	    "bench_sigma_model.py" "bench_sigma_model.py --axis-fit --trials 4000" \
	    "bench_coverage.py --sessions 80 --seed 9000"; do \
	  echo "== $$b --check $(CLAIMS_FLAGS)"; \
	  $(PY) benchmarks/$$b --check $(CLAIMS_FLAGS) || failed="$$failed\n  $$b"; \
	done; \
	if [ -n "$$failed" ]; then printf "check-claims: README figures missed by:$$failed\n"; exit 1; fi; \
	echo "check-claims: every README figure met"

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache
