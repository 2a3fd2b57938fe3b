# Two commands for a fresh machine with Python 3.11 and make:
#   make demo   -- create .venv, install fscbf (core dependencies only), run the demo
#   make test   -- create .venv, install fscbf[dev], run ruff and the default test tier
#   make test-all -- also install Ray and ROS 2's wheels, run every test (what CI runs)
#   make docs   -- install fscbf[docs], build the documentation site (build/site)
#   make dist   -- build the sdist and the wheel into dist/ and check them (twine)
#   make dist-check -- also install the wheel alone in a fresh venv and run the studies
PYTHON ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-dev
ALL_STAMP := $(VENV)/.installed-test-all
BENCH_STAMP := $(VENV)/.installed-bench
DOCS_STAMP := $(VENV)/.installed-docs

.PHONY: demo test test-all coverage lint docs dist dist-check bench bench-quick clean clean-cache

CORE_STAMP := $(VENV)/.installed-core

$(CORE_STAMP): pyproject.toml
	@echo "make: installing fscbf and its core dependencies (jax, equinox, numpy, scipy,"
	@echo "      matplotlib, typer, rich, pillow, pyyaml, pyastar2d) into $(VENV)"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(CORE_STAMP)

# fscbf[dev] in one pip run (the core comes with it): one resolution, not two
$(STAMP): pyproject.toml
	@echo "make: installing fscbf[dev] (the core, pytest, ruff, the test references cvxpy,"
	@echo "      clarabel, osqp, daqp, scikit-image, pysocialforce, hj-reachability) into $(VENV)"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(CORE_STAMP) $(STAMP)

$(ALL_STAMP): pyproject.toml $(STAMP)
	@echo "make: installing fscbf[test-all] (fscbf[dev] plus Ray and ROS 2's PyPI wheels)"
	$(BIN)/python -m pip install --quiet -e '.[test-all]'
	touch $(ALL_STAMP)

$(BENCH_STAMP): pyproject.toml $(ALL_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[bench]'
	touch $(BENCH_STAMP)

demo: $(CORE_STAMP)
	@echo "make demo: the crowd case study (paper Fig. 5) under the CBF-QP and the FS-CBF-QP"
	$(BIN)/fscbf demo --out results/demo

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples tools
	$(BIN)/ruff format --check src tests benchmarks examples tools

# the default tier: every module against its references at small sizes (README: Development).
# Compiled programs persist in .pytest_cache/fscbf-jax (make clean-cache empties it);
# --dist worksteal: a file's tests mostly stay on one worker (its programs compile once),
# and a worker that runs dry takes tests from the other
test: lint
	$(BIN)/python -m pytest -q -n 2 --dist worksteal

# every test: the default tier, the acceptance runs marked `slow`, Ray and ROS 2
test-all: lint $(ALL_STAMP)
	FSCBF_TEST_ALL=1 $(BIN)/python -m pytest -q -n 2 --dist worksteal -m 'not child_only'

# the default tier's line coverage of src/fscbf (code run only in a child process, such
# as the ROS 2 nodes, is not measured)
coverage: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist worksteal --cov=fscbf --cov-report=term-missing:skip-covered

clean-cache:
	rm -rf .pytest_cache/fscbf-jax

$(DOCS_STAMP): pyproject.toml $(CORE_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

# the documentation site -> build/site; strict: a broken reference, snippet or figure
# fails. Its figures are made here, by the commands the pages describe (docs/figures/);
# MathJax is vendored from the npm registry (pinned and checked; downloaded once, into
# docs/javascripts/vendor/), so the site needs no network. Then every page is checked
# (tools/docs_site.py): links and #fragments, images, no asset from another host, and, in
# headless Chromium where one is installed, every formula typeset (without one: the
# static checks only; FSCBF_DOCS_REQUIRE_BROWSER=1 makes that a failure). api.github.com:
# mkdocs-material's repository stars and forks beside repo_url, fetched by script, left
# out offline
docs: $(DOCS_STAMP)
	FSCBF_NO_CACHE=1 $(BIN)/fscbf demo --no-animate --out docs/figures/demo
	FSCBF_NO_CACHE=1 $(BIN)/fscbf three-circles --out docs/figures/three_circles
	$(BIN)/python tools/docs_site.py fetch-mathjax docs/javascripts/vendor/mathjax
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict
	$(BIN)/python tools/docs_site.py check build/site --allow-host api.github.com

DIST_STAMP := $(VENV)/.installed-dist

$(DIST_STAMP): pyproject.toml $(CORE_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dist]'
	touch $(DIST_STAMP)

# the sdist and the wheel (python -m build, in its own isolated environment), checked
dist: $(DIST_STAMP)
	rm -rf dist build/lib build/bdist.*
	$(BIN)/python -m build --outdir dist .
	$(BIN)/python -m twine check --strict dist/*

# the wheel as a user gets it: a fresh venv outside the checkout (with [hj]), the CLI's
# studies run from an empty folder (tools/check_wheel.py)
dist-check: dist
	$(PYTHON) -u tools/check_wheel.py dist/fscbf-*.whl

bench: $(BENCH_STAMP)
	$(BIN)/fscbf --no-cache bench --json results/bench/bench.json
	$(BIN)/python benchmarks/bench_compile.py --json results/bench/compile.json
	$(BIN)/python benchmarks/bench_hospital.py --json results/bench/hospital.json
	$(BIN)/python benchmarks/bench_ros2.py --duration 60 --json results/bench/ros2.json
	$(BIN)/python benchmarks/bench_long_process.py --json results/bench/long_process.json

# the suite at small sizes, under a minute (CI runs it after the tests)
bench-quick: $(BENCH_STAMP)
	$(BIN)/fscbf --no-cache bench --quick --json results/bench/bench-quick.json
	$(BIN)/python benchmarks/bench_ros2.py --duration 5 --json results/bench/ros2-quick.json

clean:
	rm -rf $(VENV) results .pytest_cache dist
