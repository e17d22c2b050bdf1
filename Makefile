# The two set-up commands of the README: `make run` and `make test`.
# Both create (or refresh) the local virtualenv .venv first, so either works as the first command typed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= small
WORKDIR ?= runs/$(PRESET)

.PHONY: install test run bench lint clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

run: $(STAMP)
	$(PY) -m experiments.world --preset $(PRESET) --workdir $(WORKDIR)/world --cache-dir $(WORKDIR)/cache
	$(PY) -m experiments.score --preset $(PRESET) --workdir $(WORKDIR)/score --cache-dir $(WORKDIR)/cache

lint: $(STAMP)
	$(PY) -m ruff check dynvla_jax experiments benchmarks tests

bench: $(STAMP)
	$(PY) -m benchmarks.world_throughput --preset small

clean:
	rm -rf $(VENV) .pytest_cache
