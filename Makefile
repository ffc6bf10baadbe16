# The two set-up commands of the README: `make demo` and `make test`. Each creates .venv and
# installs what it needs; nothing has to be installed by hand first.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# The package is installed in strict editable mode: a link tree that maps the top-level component
# folders to activeface.<component>, which mypy can follow (the default import hook it cannot).
EDITABLE := --no-deps -e . --config-settings editable_mode=strict
# The suite starts hundreds of `activeface` processes; without bytecode caches each one compiles
# every module it imports again (~0.6 s a start here). __pycache__/ is ignored by git.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: demo test test-fast test-pythons lint typecheck bench-server bench-check clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# Dependencies are reinstalled only when pyproject.toml changes.
$(VENV)/.deps-demo: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[server,sim,edge]'
	touch $@

$(VENV)/.deps-server: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[server]'
	touch $@

$(VENV)/.deps-dev: pyproject.toml | $(BIN)/python
	$(BIN)/pip install --quiet -e '.[server,sim,train,robots,dev]'
	touch $@

# The other Pythons of requires-python that make test runs, each with a venv of its own under
# .venv: 3.10 (JetPack 6's, docs/robots.md) and 3.12. They get the edge, the robot drivers, the
# recognition service (the edge's tests talk to a real one) and the test runner, in the default
# editable mode: an import hook, no link tree under build/ (mypy runs on 3.11 alone).
OTHER_PYTHONS := 3.10 3.12
OTHER_VENVS := $(OTHER_PYTHONS:%=$(VENV)/py%)

# python3.X from PATH, else pyenv's build of it (pyenv's shims answer only for the versions that
# `pyenv global` names).
$(OTHER_VENVS:%=%/bin/python): $(VENV)/py%/bin/python:
	@python=$$(for candidate in python$* $${PYENV_ROOT:-$(HOME)/.pyenv}/versions/$*.*/bin/python$*; do \
	  "$$candidate" -c '' 2>/dev/null && { echo "$$candidate"; break; }; done); \
	if [ -z "$$python" ]; then \
	  echo "make: no Python $* (python$* on PATH, or pyenv's $*.x)" >&2; exit 1; \
	fi; \
	echo "$$python -m venv $(VENV)/py$*"; "$$python" -m venv $(VENV)/py$*
	$(VENV)/py$*/bin/pip install --quiet --upgrade pip

$(OTHER_VENVS:%=%/.deps-edge): $(VENV)/py%/.deps-edge: pyproject.toml | $(VENV)/py%/bin/python
	$(VENV)/py$*/bin/pip install --quiet -e '.[edge,robots,server,test]'
	touch $@

# Debian tools the tests use, installed once (as root or with sudo): Chromium and ChromeDriver
# for the browser test; docker-compose (v1: validates compose files without an engine), promtool
# and nginx (nginx -t and a live run of deploy/nginx/nginx.conf; Debian's policy-rc.d keeps the
# package from starting a server of its own) for the deploy/ tests; PostgreSQL's server for the
# tests' private cluster (tests/postgres.py). Re-checked when this Makefile changes, so a tool
# added here reaches checkouts that installed the earlier ones.
SUDO := $(if $(filter 0,$(shell id -u)),,sudo)
APT_INSTALL := $(SUDO) apt-get install -y -q
$(VENV)/.debian-tools: Makefile | $(BIN)/python
	@if [ "$$(PATH=$$PATH:/usr/sbin command -v chromium chromedriver docker-compose promtool nginx | wc -l)" -ne 5 ] || \
	  ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
	  $(SUDO) apt-get update -q >/dev/null && \
	  $(APT_INSTALL) chromium chromium-driver docker-compose postgresql >/dev/null && \
	  $(APT_INSTALL) --no-install-recommends prometheus nginx-light >/dev/null; \
	fi
	touch $@

demo: $(VENV)/.deps-demo
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface demo

# make test's workers (pytest-xdist): more than the cores, as most tests wait on processes,
# sockets and timeouts rather than compute. A module's tests stay on one worker (its module
# fixtures are built once); `make test TEST_WORKERS=0` runs one process.
TEST_WORKERS ?= 4
PARALLEL := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadscope)

test: $(VENV)/.deps-dev $(VENV)/.debian-tools
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	cd build/__editable__.activeface-*/ && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p activeface
	$(BIN)/pytest $(PARALLEL)
	$(MAKE) --no-print-directory test-pythons

# On the other Pythons: the tests of what `activeface[edge,robots]` installs (the core's Zenoh
# contract, frames, decision rule and flags; the edge; the robot drivers). Left out there, as
# they need the simulator (PyBullet, torch) or a browser: the demo, the local stack and the Zenoh
# fault tests (a simulated drone), and the server, sim, training and deploy folders (3.11 only).
EDGE_TESTS := tests/test_protocol.py tests/test_frames.py tests/test_decision.py \
	tests/test_options.py tests/client tests/robots
EDGE_TESTS_LEFT_OUT := tests/client/test_demo.py tests/client/test_stack.py \
	tests/client/test_zenoh_faults.py

# One Python after the other: run side by side on two cores, the latency bounds of the edge's
# process tests (frames commanded within tens of ms) flaked.
test-pythons: $(OTHER_VENVS:%=%/.deps-edge)
	$(MAKE) --no-print-directory $(OTHER_PYTHONS:%=test-py%)

.PHONY: $(OTHER_PYTHONS:%=test-py%)
$(OTHER_PYTHONS:%=test-py%): test-py%: $(VENV)/py%/.deps-edge
	$(VENV)/py$*/bin/pytest -q $(PARALLEL) $(EDGE_TESTS) $(EDGE_TESTS_LEFT_OUT:%=--ignore=%)

# The unit tests alone (no processes, servers, browsers or renders): a quick check while working.
# `make test` runs them and every other test.
test-fast: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/pytest -m "not integration and not slow" -q --no-processes

lint: $(VENV)/.deps-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	cd build/__editable__.activeface-*/ && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p activeface

bench-server: $(VENV)/.deps-server
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface bench server --json

# The latency guard of a developer's stop (not CI): bench server, pipeline and recognizer against
# docs/benchmarks.accepted.json, failing when a figure is more than 25 % worse. Run it on an idle
# machine; `activeface bench check --update` makes an accepted change's figures the new ones.
bench-check: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface bench check

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .pytest_cache .ruff_cache

# Reliability (docs/reliability.md): the 16-client load run, the long kill -9 soak, the audit.
.PHONY: load soak audit

load: $(VENV)/.deps-server
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface bench load --clients 16 --seconds 60 --json

# The kill -9 test of `make test` (2 rounds), many more times.
SOAK_ROUNDS ?= 25
soak: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	ACTIVEFACE_SOAK_ROUNDS=$(SOAK_ROUNDS) $(BIN)/pytest tests/server/test_faults.py -q -s

# --strict: a dependency the vulnerability service could not look up fails the audit instead of
# passing as clean; the project itself is not on PyPI (--skip-editable).
audit: $(VENV)/.deps-dev
	$(BIN)/pip-audit --strict --skip-editable --progress-spinner off

# Training (docs/training.md). `make caches`: the recipes' people (seed 1) and render caches of
# both setups at the deployed 1024x768 recognition camera, with the oracle of each; `make
# policies`: each shipped policy from seeds (people -> cache -> train -> export -> evaluation).
# Every stage resumes: rerun after an interruption.
.PHONY: caches policies policy-setup1 policy-setup2
caches: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface train --recipe setup1 --until cache
	$(BIN)/activeface train --recipe setup2 --until cache
	$(BIN)/activeface sim cache oracle cache/setup1 --budget 400 --md cache/setup1/oracle.md
	$(BIN)/activeface sim cache oracle cache/setup2 --budget 400 --md cache/setup2/oracle.md

policy-setup1 policy-setup2: $(VENV)/.deps-dev
	$(BIN)/pip install --quiet $(EDITABLE)
	$(BIN)/activeface train --recipe $(patsubst policy-%,%,$@)

policies: policy-setup1 policy-setup2

# docs/architecture.md's picture, from its text source (Graphviz, installed here when missing).
.PHONY: architecture
architecture:
	@command -v dot >/dev/null || ($(SUDO) apt-get update -q >/dev/null && $(APT_INSTALL) graphviz >/dev/null)
	dot -Tpng -Gdpi=100 docs/architecture/architecture.dot -o docs/architecture/architecture.png
