# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the suite).
# Both create .venv themselves; torch==2.13.0 is installed first so that pip never pulls a CUDA build.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=
LINTED := tlprob tests benchmarks docs

.PHONY: install demo test docs corpus models calibration calibrated-report bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[sim,test,docs]'
	$(BIN)/python -c "from tlprob.inference.fast import compile_ahead; compile_ahead()"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/tlprob demo --out out/demo

# Lint and format check first (seconds), then the suite.
test: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)
	$(BIN)/python -m pytest -n 2 -q $(PYTEST_ARGS)

# The documentation site, built strict (warnings are errors) into out/site; tests/test_docs.py builds it too.
docs: $(STAMP)
	$(BIN)/mkdocs build --strict --site-dir out/site

corpus: $(STAMP)
	$(BIN)/tlprob simulate --out tlprob/assets/corpus

models: $(STAMP)
	$(BIN)/tlprob train --out tlprob/assets/models --work runs/train

# An independent 192-run corpus (seed 7, about 13 min) to recalibrate on and to score on beside the test split
runs/calibration/meta.json: | $(STAMP)
	$(BIN)/tlprob simulate --out runs/calibration --runs 192 --seed 7

# The shipped calibration (calibration_<variant>.json): fitted on that corpus's training split, which the
# policies never saw; benchmarks/bench_calibration.py scores it on the corpus's test split
calibration: $(STAMP) runs/calibration/meta.json
	$(BIN)/tlprob calibrate --corpus runs/calibration --splits train --prob-windows 600 --out tlprob/assets/models

calibrated-report: $(STAMP) runs/calibration/meta.json
	$(BIN)/tlprob report --calibration-corpus runs/calibration --prob-windows 1500 --out out/report-calibrated

bench: $(STAMP) runs/calibration/meta.json
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache
