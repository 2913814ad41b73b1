# The two commands a newcomer needs: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install run test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

run: install
	$(VENV)/bin/megcal serve --host 127.0.0.1 --port 8000 --print-admin-token

test: install
	$(PY) -m pytest

bench: install
	$(PY) bench/solve.py

clean:
	rm -rf $(VENV) megcal-data .pytest_cache
