# The two commands a new user runs (README): `make run` and `make test`.
# Both create or update .venv from pyproject.toml, installing the Debian
# packages the machine lacks first (packaging/system-deps.sh).

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
STAMP  := $(VENV)/.installed-stamp
CONFIG ?= configs/demo.toml

.PHONY: run test lint bench accuracy deps deb clean

$(STAMP): pyproject.toml packaging/system-deps.sh
	bash packaging/system-deps.sh
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "palletd needs Python 3.11, found " + sys.version.split()[0] + " at $(PYTHON); set PYTHON=/path/to/python3.11")'
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q --upgrade pip
	$(VENV)/bin/python -m pip install -q -e '.[test]'
	@test -x $(VENV)/bin/palletd
	touch $(STAMP)

deps: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/palletd run --config $(CONFIG)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest

bench: $(STAMP)
	$(VENV)/bin/python -m benchmarks $(BENCH_ARGS)

# The estimator's accuracy targets on simulator scenarios (seeds never tuned on); docs/accuracy.md from its JSON.
accuracy: $(STAMP)
	$(VENV)/bin/python -m benchmarks.accuracy $(ACCURACY_ARGS)

# dist/palletd_<version>_<arch>.deb: the app in its own venv under /opt/palletd (packaging/build-deb.sh).
deb: $(STAMP)
	BUILD_PYTHON=$(CURDIR)/$(VENV)/bin/python bash packaging/build-deb.sh dist

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
