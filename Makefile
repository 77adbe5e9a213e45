# Newcomer commands: `make demo` (the quick reproduction) and `make test`.
# Both create .venv in the repository root when it is missing and install everything into it.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test install clean-venv bench demo reproduce

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install --disable-pip-version-check -q -e '.[test]'
	$(PY) -m pip install --disable-pip-version-check -q --no-deps lyft-dataset-sdk==0.0.8
	$(PY) -m pip install --disable-pip-version-check -q --no-deps l5kit==1.5.0
	@touch $(STAMP)

install: $(STAMP)

# The quick reproduction of the paper's experiments on the built-in default (report in out/demo).
demo: $(STAMP)
	$(VENV)/bin/sparseloc demo --out out/demo

# The full reproduction (about 20 min on two cores).
reproduce: $(STAMP)
	$(VENV)/bin/sparseloc reproduce --out out/reproduce

test: $(STAMP)
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_map_index.py
	$(PY) benchmarks/bench_costmap.py
	$(PY) benchmarks/bench_render.py
	$(PY) benchmarks/bench_backend.py
	$(PY) benchmarks/bench_perception.py
	$(PY) benchmarks/bench_parallel.py

clean-venv:
	rm -rf $(VENV)
