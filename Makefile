# The two set-up commands of the README: `make run` and `make test`.
# Both create (or refresh) the local virtualenv .venv first, so either works as the first command typed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= small
WORKDIR ?= runs/$(PRESET)

VERIFY_VENV := .venv-verify
VPY := $(VERIFY_VENV)/bin/python
VSTAMP := $(VERIFY_VENV)/.installed

.PHONY: install test run bench lint clean verify

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

install: $(STAMP)

# The LPIPS reference check in its own venv: torch, torchvision and lpips (the `verify` extra) stay out
# of .venv. About 6.4 GB and 2.5 min to build (torch 2.14.1 is a CUDA build; pip takes it from local files).
$(VSTAMP): pyproject.toml
	@test -x $(VPY) || $(PYTHON) -m venv $(VERIFY_VENV)
	$(VPY) -m pip install --quiet --upgrade pip
	$(VPY) -m pip install --quiet -e ".[verify]"
	@touch $(VSTAMP)

verify: $(VSTAMP)
	$(VPY) -m pytest -q -s tests_verify

# Two pytest-xdist workers, a test file each at a time (module fixtures stay in one process), with
# glibc's malloc tunables for XLA:CPU (dynvla_jax/hostenv.py; `python -m experiments.X` sets them itself).
TEST_WORKERS ?= 2
test: $(STAMP)
	GLIBC_TUNABLES="$$($(PY) -m dynvla_jax.hostenv)" $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

run: $(STAMP)
	$(PY) -m experiments.pipeline --preset $(PRESET) --workdir $(WORKDIR)

lint: $(STAMP)
	$(PY) -m ruff check dynvla_jax experiments benchmarks tests tests_verify

bench: $(STAMP)
	$(PY) -m benchmarks.world_throughput --preset small

clean:
	rm -rf $(VENV) $(VERIFY_VENV) .pytest_cache
