# The two commands of the README: `make demo` and `make test`.
# Both create (or refresh) .venv with the pinned dependencies, then run.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.visuomotor-installed
PYTEST_ARGS ?=

export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
# One BLAS thread per process: the nodes, tests and experiments run side by side on few
# cores, and a multi-threaded OpenBLAS there made single SVDs ten times slower.
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: all venv demo demo-core test bench experiments soak lint docs clean

all: test

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m visuomotor_ros.graph_demo
	$(PY) -m visuomotor_ros.docs

demo-core: $(STAMP)
	$(PY) -m visuomotor_ros.demo

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) scripts/bench_core.py
	$(PY) scripts/bench_latency.py
	$(PY) scripts/bench_latency.py --stages
	$(PY) scripts/bench_latency.py --stages --idle 0.03
	$(PY) scripts/bench_latency.py --hops
	$(PY) -m visuomotor_ros.docs

# Every experiment of docs/experiments.md (Sec. VIII and beyond), into results/, each with
# the learner arms paper, tiles, rig and hybrid on identical frames; then the docs' tables
# are re-rendered from the JSON (make docs).
experiments: $(STAMP)
	$(PY) -m visuomotor_ros.experiments.convergence
	$(PY) -m visuomotor_ros.experiments.adaptation
	$(PY) -m visuomotor_ros.experiments.prediction
	$(PY) -m visuomotor_ros.experiments.accuracy
	$(PY) -m visuomotor_ros.experiments.servo_benchmark
	$(PY) -m visuomotor_ros.docs

soak: $(STAMP)
	$(PY) scripts/soak.py
	$(PY) -m visuomotor_ros.docs

lint: $(STAMP)
	$(PY) -m flake8

# Render the generated tables of README.md and docs/ from the parameter specs and results/*.json.
docs: $(STAMP)
	$(PY) -m visuomotor_ros.docs

clean:
	rm -rf $(VENV) build install log results/*.tmp
