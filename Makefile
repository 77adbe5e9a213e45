# Newcomer commands: `make demo` (arrives with the end-to-end issue) and `make test`.
# Both create .venv in the repository root when it is missing and install everything into it.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: test install clean-venv bench demo

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --disable-pip-version-check -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install --disable-pip-version-check -q -e '.[test]'
	$(PY) -m pip install --disable-pip-version-check -q --no-deps lyft-dataset-sdk==0.0.8
	@touch $(STAMP)

install: $(STAMP)

# Until the end-to-end reproduction lands: simulate a short drive and localize in it (oracle perception).
demo: $(STAMP)
	$(VENV)/bin/sparseloc simulate drive --out out/demo/drive --length-km 0.5 --seed 0 --overwrite
	$(VENV)/bin/sparseloc localize --sequence out/demo/drive --oracle --out out/demo/localize
	@echo "results: out/demo/localize (trajectory.tum, metrics.json, errors.png)"

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_map_index.py
	$(PY) benchmarks/bench_costmap.py
	$(PY) benchmarks/bench_render.py
	$(PY) benchmarks/bench_backend.py
	$(PY) benchmarks/bench_perception.py

clean-venv:
	rm -rf $(VENV)
