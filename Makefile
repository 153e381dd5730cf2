# make demo: plan Task 2 (the main job); make test: the test suite. Each does every install step itself:
# Debian's IPOPT (for cyipopt), a virtual environment in .venv, and jaxplan in editable mode.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.jaxplan-installed
OUT ?= out

.PHONY: demo test install bench clean

install: $(STAMP)

$(STAMP): pyproject.toml tools/install-system-deps
	tools/install-system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/jaxplan fk
	$(VENV)/bin/jaxplan plan task2 --out $(OUT)/task2

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
