# The two commands a newcomer needs: `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install system-packages run test test-fast bench clean

# Where `make run` listens: `make run PORT=8123 HOST=0.0.0.0`.
HOST ?= 127.0.0.1
PORT ?= 8000

# `make run` needs the service alone; `make install` (and the test targets) add the test tools.
# A fresh clone's `make run` (the README's walk-through) installs no pytest, Playwright or schemathesis.
RUN_STAMP := $(VENV)/.installed-run

# The lock-in's C pass is built by the editable install: an edit to it installs again.
$(RUN_STAMP): pyproject.toml megcal_core/_lockin_pass.c
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $(RUN_STAMP)

$(STAMP): $(RUN_STAMP)
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The Debian packages the tests drive (chromium, poppler-utils, nginx), installed when missing.
system-packages:
	@.ci/system-packages

# The admin token is the last line printed, once the server is up (none when it cannot start).
run: $(RUN_STAMP)
	$(VENV)/bin/megcal serve --host $(HOST) --port $(PORT) --print-admin-token

# The whole suite on SQLite, spread over two pytest workers (pytest-xdist, one test file per worker
# at a time, so that module-scoped servers and MNE worlds are made once; five service files took
# 116 s in one process and 88 s on two workers, for 14 % more CPU), and beside it, in a third
# process, the database tests again on PostgreSQL when MEGCAL_TEST_DATABASE_URL is set or a server
# answers at 127.0.0.1:5432 (each test server gets a fresh database there, dropped after; see
# tests/service/databases.py). The PostgreSQL pass's output follows the SQLite pass's.
#
# Which tests run on PostgreSQL: those marked `database` (a module's pytestmark or a test's own
# mark), the tests whose outcome depends on the database: storage and its transactions, the
# queue's claims, leases and cancels, migrations, uploads and their races, activation and its
# races, bad input that must leave nothing half-stored, and the refusals that meet a column's
# width or an integer's range; plus those marked `postgres` (PostgreSQL only). Tests of the HTTP
# edge (problem+json wording, schema fuzzing, the command line, FIF parsing, figures, the
# browser) reach the database the same way on both and run once, on SQLite.
#
# Last measured on this 2-core machine: see README.md (Tests).
PG_TEST_URL := postgresql+psycopg://postgres@127.0.0.1:5432/postgres
PG_LOG := $(VENV)/postgres-pass.log
SQLITE_PASS := -n 2 --dist loadfile -m "not postgres"
PG_PASS := -m "database or postgres" tests/service

test: install system-packages
	@url="$${MEGCAL_TEST_DATABASE_URL:-}"; \
	if [ -z "$$url" ] && $(PY) -c "import socket; socket.create_connection(('127.0.0.1', 5432), 1)" 2>/dev/null; then \
		url="$(PG_TEST_URL)"; \
	fi; \
	if [ -z "$$url" ]; then \
		echo "== no PostgreSQL (MEGCAL_TEST_DATABASE_URL unset, nothing at 127.0.0.1:5432): SQLite only"; \
		MEGCAL_TEST_DATABASE_URL= $(PY) -m pytest $(SQLITE_PASS); \
		exit $$?; \
	fi; \
	echo "== the whole suite on SQLite; the database tests on PostgreSQL ($$url) run beside it"; \
	MEGCAL_TEST_DATABASE_URL="$$url" $(PY) -m pytest -p no:cacheprovider $(PG_PASS) > $(PG_LOG) 2>&1 & pg=$$!; \
	MEGCAL_TEST_DATABASE_URL= $(PY) -m pytest $(SQLITE_PASS); sqlite=$$?; \
	wait $$pg; postgres=$$?; \
	echo "== the database tests again, on PostgreSQL ($$url)"; cat $(PG_LOG); \
	[ $$sqlite -eq 0 ] && [ $$postgres -eq 0 ]

# The edit loop: the engine's tests but the slow ones, and the service tests that
# need no server process (the app in-process over ASGI, the migrations, the house rules).
FAST_SERVICE := tests/service/test_house_service.py tests/service/test_migrations.py \
	tests/service/test_api_auth.py tests/service/test_reupload.py
# Left to make test: the race needs the real server; the point-model comparison is the
# heaviest engine test not marked slow (over half the target's time on its own).
FAST_SKIP := --deselect tests/service/test_reupload.py::test_of_two_concurrent_puts_of_one_coil_exactly_one_wins \
	--deselect tests/test_mne_sensors.py::test_a_point_model_of_the_same_data_does_measurably_worse

# One process: 79 s wall, 59 s CPU on the loaded machine; two xdist workers took 93 s there
# (the second worker's collection costs 10 s of CPU), so it stays one.
test-fast: install
	MEGCAL_TEST_DATABASE_URL= $(PY) -m pytest -q -m "not slow" tests/test_*.py $(FAST_SERVICE) $(FAST_SKIP)

bench: install
	$(PY) bench/solve.py

clean:
	rm -rf $(VENV) megcal-data .pytest_cache
