# The two commands a newcomer needs: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install system-packages run test bench clean

# Where `make run` listens: `make run PORT=8123 HOST=0.0.0.0`.
HOST ?= 127.0.0.1
PORT ?= 8000

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The Debian packages the tests drive (chromium, poppler-utils, nginx), installed when missing.
system-packages:
	@.ci/system-packages

# The admin token is the last line printed, once the server is up (none when it cannot start).
run: install
	$(VENV)/bin/megcal serve --host $(HOST) --port $(PORT) --print-admin-token

# The whole suite on SQLite, then the service suite again on PostgreSQL when
# MEGCAL_TEST_DATABASE_URL is set or a server answers at 127.0.0.1:5432 (each
# test server gets a fresh database there, dropped after; see tests/service/databases.py).
PG_TEST_URL := postgresql+psycopg://postgres@127.0.0.1:5432/postgres

test: install system-packages
	MEGCAL_TEST_DATABASE_URL= $(PY) -m pytest -m "not postgres"
	@url="$${MEGCAL_TEST_DATABASE_URL:-}"; \
	if [ -z "$$url" ] && $(PY) -c "import socket; socket.create_connection(('127.0.0.1', 5432), 1)" 2>/dev/null; then \
		url="$(PG_TEST_URL)"; \
	fi; \
	if [ -n "$$url" ]; then \
		echo "== the service suite again, on PostgreSQL ($$url)"; \
		MEGCAL_TEST_DATABASE_URL="$$url" $(PY) -m pytest tests/service; \
	else \
		echo "== no PostgreSQL (MEGCAL_TEST_DATABASE_URL unset, nothing at 127.0.0.1:5432): SQLite only"; \
	fi

bench: install
	$(PY) bench/solve.py

clean:
	rm -rf $(VENV) megcal-data .pytest_cache
