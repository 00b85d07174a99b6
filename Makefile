# memscal developer and user entry points. Each target creates .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "memscal needs Python >= 3.11 (gtsam wheels start at 3.11)")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

## demo: start the calibration service, simulate a 1-hour drive, submit it, follow progress, fetch by serial, compare with the filter, dS table
demo: $(STAMP)
	$(BIN)/python -m memscal.demo --out demo-output

## test: lint + the default test suite (under 10 minutes on 2 cores), then the slow accuracy tests
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -m "not slow" -q -n 2 --dist loadfile --durations=15
	$(BIN)/python -m pytest -m slow -q; rc=$$?; [ $$rc -eq 0 ] || [ $$rc -eq 5 ]

## test-fast: the default suite without slow tests
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow" -q -n 2 --dist loadfile --durations=15

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

## bench: log I/O, simulation, smoother speed and accuracy, filter, comparison, robustness on independent logs, self-tuning, factory bench, noise, pipeline, service, capture, import
bench: $(STAMP)
	$(BIN)/python benchmarks/bench_log_io.py
	$(BIN)/python benchmarks/bench_simulate.py
	$(BIN)/python benchmarks/bench_calibrate.py
	$(BIN)/python benchmarks/bench_calibrate_accuracy.py
	$(BIN)/python benchmarks/bench_ekf.py
	$(BIN)/python benchmarks/bench_compare.py
	$(BIN)/python benchmarks/bench_robustness.py --out build/bench-robustness.jsonl
	$(BIN)/python benchmarks/bench_self_tuning.py --out build/bench-self-tuning.jsonl
	$(BIN)/python benchmarks/bench_bench.py --seeds 20 --pair-seeds 2
	$(BIN)/python benchmarks/bench_noise.py --seeds 40
	$(BIN)/python benchmarks/bench_service.py
	$(BIN)/python benchmarks/bench_capture.py
	$(BIN)/python benchmarks/bench_import.py --driving-s 600
	$(BIN)/python benchmarks/bench_pipeline.py --seeds 1 2 3 --out build/bench-pipeline

clean:
	rm -rf $(VENV) demo-output .pytest_cache build
