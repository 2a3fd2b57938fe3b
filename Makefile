# Two commands for a fresh machine with Python 3.11 and make:
#   make demo   -- create .venv, install fscbf (core dependencies only), run the demo
#   make test   -- create .venv, install fscbf[dev], run the test suite
#   make docs   -- install fscbf[docs], build the documentation site (build/site)
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
DOCS_STAMP := $(VENV)/.installed-docs

.PHONY: demo test test-slow lint docs bench bench-quick clean

CORE_STAMP := $(VENV)/.installed-core

$(CORE_STAMP): pyproject.toml
	@echo "make: installing fscbf and its core dependencies (jax, equinox, numpy, scipy,"
	@echo "      matplotlib, typer, rich, pillow, pyyaml, pyastar2d) into $(VENV)"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(CORE_STAMP)

$(STAMP): pyproject.toml $(CORE_STAMP)
	@echo "make: installing fscbf[dev] (pytest, ruff, the test references cvxpy, clarabel,"
	@echo "      osqp, daqp, cvxpylayers, scikit-image, pysocialforce, Ray, hj-reachability"
	@echo "      and ROS 2's PyPI wheels) into $(VENV)"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(CORE_STAMP)
	@echo "make demo: the crowd case study (paper Fig. 5) under the CBF-QP and the FS-CBF-QP"
	$(BIN)/fscbf demo --out results/demo

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/ruff format --check src tests benchmarks examples
	$(BIN)/python -m pytest -q -n 2

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 -m slow

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/ruff format --check src tests benchmarks examples

$(DOCS_STAMP): pyproject.toml $(CORE_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

# the documentation site -> build/site; strict: a broken reference, snippet or figure
# fails. Its figures are made here, by the commands the pages describe (docs/figures/)
docs: $(DOCS_STAMP)
	FSCBF_NO_CACHE=1 $(BIN)/fscbf demo --no-animate --out docs/figures/demo
	FSCBF_NO_CACHE=1 $(BIN)/fscbf three-circles --out docs/figures/three_circles
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: $(STAMP)
	$(BIN)/fscbf --no-cache bench --json results/bench/bench.json
	$(BIN)/python benchmarks/bench_compile.py --json results/bench/compile.json
	$(BIN)/python benchmarks/bench_hospital.py --json results/bench/hospital.json
	$(BIN)/python benchmarks/bench_ros2.py --duration 60 --json results/bench/ros2.json

# the suite at small sizes, under a minute (CI runs it after the tests)
bench-quick: $(STAMP)
	$(BIN)/fscbf --no-cache bench --quick --json results/bench/bench-quick.json
	$(BIN)/python benchmarks/bench_ros2.py --duration 5 --json results/bench/ros2-quick.json

clean:
	rm -rf $(VENV) results .pytest_cache
