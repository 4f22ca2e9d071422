# Two commands: `make run` (set up, migrate, load the demo, serve) and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
PIPC := $(PIP) install -q -c constraints.txt

.PHONY: run test test-rest test-all setup setup-dev serve controller bench lint format clean screenshots soak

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
	# Lite and Heavy, so that their tests and benchmarks run (landmark files from the npm registry).
	# Optional models: without the registry their tests skip and say why, the rest goes on.
	$(PY) scripts/build_pose_model.py --model lite --model heavy || echo "lite/heavy pose models not built"
	# axe-core for the accessibility tests (tests/test_accessibility.py, in Chromium): without
	# npm or the registry they skip and say why, except where APP_TEST_REQUIRE_AXE=1 (CI).
	npm install --no-save --no-audit --no-fund --prefix build/axe axe-core@4.11.4 || echo "axe-core not installed: the accessibility tests will skip"
	touch $@

setup: $(VENV)/.run
setup-dev: $(VENV)/.dev

# `make run HOST=0.0.0.0` serves the lab network (the tablet link then carries this machine's
# LAN address, printed at start; APP_PUBLIC_URL names another); PORT=N another port. Only
# values given on the command line count: a HOST or PORT in the environment is left alone.
RUN_OPTS := $(if $(filter command line,$(origin HOST)),--host $(HOST)) $(if $(filter command line,$(origin PORT)),--port $(PORT))
RUN_ENV := $(if $(filter command line,$(origin PORT)),APP_PORT=$(PORT))
run: setup
	$(PY) -m app migrate
	$(RUN_ENV) $(PY) -m app load-demo
	# The controller runs as its own process beside the server (a crash of one leaves the
	# other up); it stops when the server stops.
	$(RUN_ENV) $(PY) -m app controller & ctl=$$!; trap 'kill $$ctl 2>/dev/null' EXIT INT TERM; $(PY) -m app serve $(RUN_OPTS)

controller: setup
	$(PY) -m app controller

# Two halves, both run by .ci/run. `make test` is the quick suite (under 4 minutes on 2 cores):
# every test but the browser walks (markers: browser), the tests over 3 s (slow) and the load
# and crash harnesses. `make test-rest` runs those: the browser and slow tests on every core,
# then the load and crash harnesses alone, since they measure timing under a load they make
# themselves. `make test-all` is both.
QUICK := not slow and not browser and not load and not crash
test: setup-dev
	$(PY) -m pytest -q -n auto -m "$(QUICK)"

test-rest: setup-dev
	# loadgroup: a module's tests that share one costly fixture (xdist_group) run on one worker.
	$(PY) -m pytest -q -n auto --dist loadgroup -m "(slow or browser) and not load and not crash"
	$(PY) -m pytest -q -m "load or crash"

test-all: test test-rest

bench: setup-dev
	$(PY) scripts/bench.py

# A lab-day soak (tests/harness/soak.py): 16 participants through each template with a real
# day's irregular events, the controller at 20 Hz, two dashboards polling, on SQLite and then
# PostgreSQL; at the end every export, verify, every study's results, the server's memory
# curve and the logs' error lines. About 15 minutes a database; SOAK_OPTS="--participants 4
# --db sqlite" for a short day. The figures go to var/soak.json.
soak: setup-dev
	$(PY) scripts/soak.py --db both --json var/soak.json $(SOAK_OPTS)

# A PNG of every page and each page's server time (published data loaded) into var/screenshots/.
screenshots: setup-dev
	$(PY) scripts/screenshots.py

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
