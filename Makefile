# Two commands: `make run` (set up, migrate, load the demo, serve) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
PIPC := $(PIP) install -q -c constraints.txt

.PHONY: run test setup setup-dev serve controller bench lint format clean

$(VENV)/.run: pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first, pinned to the CPU wheel on disk; everything else under the same pin.
	$(PIPC) torch==2.13.0
	$(PIPC) -e .
	$(PIPC) --no-deps mediapipe==1.2.3
	# The app runs MediaPipe 1.2.3, which ships no pose model; 0.10.21 (in a throw-away venv) only supplies its TFLite files.
	$(PY) scripts/build_pose_model.py
	touch $@

$(VENV)/.dev: $(VENV)/.run
	$(PIPC) -e '.[dev]'
	touch $@

setup: $(VENV)/.run
setup-dev: $(VENV)/.dev

run: setup
	$(PY) -m app migrate
	$(PY) -m app load-demo
	# The controller runs as its own process beside the server (a crash of one leaves the
	# other up); it stops when the server stops.
	$(PY) -m app controller & ctl=$$!; trap 'kill $$ctl 2>/dev/null' EXIT INT TERM; $(PY) -m app serve

controller: setup
	$(PY) -m app controller

# Every core for the suite; the load and crash harnesses measure timing under a load they make
# themselves, so they run after it, alone.
test: setup-dev
	$(PY) -m pytest -q -n auto -m "not load and not crash"
	$(PY) -m pytest -q -m "load or crash"

bench: setup-dev
	$(PY) scripts/bench.py

lint: setup-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	# Type checks: strict for app.domain, app.storage and app.services ([tool.mypy] in pyproject.toml).
	$(VENV)/bin/mypy

format: setup-dev
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) var
