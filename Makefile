# pongexp: `make grid` runs the study, `make test` checks everything.
# TORCH_SPEC picks the torch build: the default is the CPU wheel; e.g.
#   make setup TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_SPEC ?= torch==2.13.0
STUDY ?= studies/paper.toml
# local worker processes of grid and tune: one per core (nproc, its OMP_* limits aside), each
# on 1 torch thread. Two 1-thread runs side by side make 1.45x (DQN) and 1.24x (LSTM) the
# agent steps of one run on both cores (docs/measurements.md); grid and tune start no more
# workers than cells or trials are left, so one cell left trains on every core.
# WORKERS=1: one worker process on every core.
WORKERS ?= $(shell env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 1)
# STOP_AFTER=MINUTES: grid and tune start no new cell or trial after that (running ones finish)
STOP_AFTER ?=
STOP := $(if $(STOP_AFTER),--stop-after $(STOP_AFTER))
# the stores: TRACKING_URI= / STORAGE= on the command line, else $MLFLOW_TRACKING_URI /
# $PONGEXP_STORAGE, else the embedded ones; every command below gets the same
TRACKING_URI ?= $(or $(MLFLOW_TRACKING_URI),sqlite:///mlflow.db)
STORAGE ?= $(or $(PONGEXP_STORAGE),journal:optuna.journal)
export MLFLOW_TRACKING_URI := $(TRACKING_URI)
export PONGEXP_STORAGE := $(STORAGE)

.PHONY: setup grid archive demo tune tune-report report reproduce ui dashboard bench test test-fast lint clean

setup: $(VENV)/.done

$(VENV)/.done: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_SPEC)
	$(BIN)/pip install -q -e ".[test,dashboard]"
	touch $@

# A study's finished runs travel in ARCHIVE (`make archive`): `make grid` imports them first
# (runs already in the store are skipped), so it trains only the cells the archive lacks.
# RESULTS: the study's published report, beside its archive.
RESULTS ?= results/$(basename $(notdir $(STUDY)))
ARCHIVE ?= $(RESULTS)/archive

grid: setup
	@if [ -f "$(ARCHIVE)/manifest.json" ]; then $(BIN)/pongexp import "$(ARCHIVE)"; fi
	$(BIN)/pongexp grid $(STUDY) --workers $(WORKERS) $(STOP)

# the study's finished runs and registered models (tuning: its trials and their parent run)
# -> ARCHIVE (no checkpoints, no replay)
archive: setup
	mkdir -p "$(dir $(ARCHIVE))"
	$(BIN)/pongexp export $(STUDY) "$(ARCHIVE)"

# the whole pipeline in minutes: studies/demo.toml's four cells on 2 workers, then the report
# on 16 test games per model
demo: setup
	$(BIN)/pongexp grid studies/demo.toml --workers 2
	$(BIN)/pongexp report studies/demo.toml --games 16

# like grid: the trials (their runs, their parent run and their Optuna records) of earlier
# machines come in from ARCHIVE first, and each trial that ends is exported into it
tune: setup
	$(BIN)/pongexp tune $(STUDY) --workers $(WORKERS) $(STOP) --archive "$(ARCHIVE)"

# the tuning study's figures and tables -> results/NAME (read only from STORAGE)
tune-report: setup
	$(BIN)/pongexp tune-report $(STUDY)

# the report of STUDY's registered models -> OUT (default reports/NAME)
OUT ?=
report: setup
	$(BIN)/pongexp report $(STUDY) $(if $(OUT),--out "$(OUT)")

# the published report (RESULTS) rebuilt from ARCHIVE alone in a scratch store, no test game
# played, and compared with RESULTS file by file: each file that differs named, and make fails
GAMES ?= 100
reproduce: setup
	$(BIN)/pongexp reproduce $(STUDY) --results "$(RESULTS)" --archive "$(ARCHIVE)" --games $(GAMES)

# the MLflow UI on the study's training runs (the page's address is printed)
ui: setup
	$(BIN)/pongexp ui --study $(STUDY) --tracking-uri $(TRACKING_URI)

# optuna-dashboard on the queue/tuning storage (journal file or PostgreSQL URL)
dashboard: setup
	@s="$(PONGEXP_STORAGE)"; case "$$s" in \
	  journal:*) set -- "$${s#journal:}" --storage-class JournalFileStorage ;; *) set -- "$$s" ;; esac; \
	  echo "optuna-dashboard on $$1 at http://127.0.0.1:8080"; \
	  $(BIN)/optuna-dashboard "$$@" --host 127.0.0.1 --port 8080

bench: setup
	$(BIN)/pongexp bench --study $(STUDY)

lint: setup
	$(BIN)/ruff check pongexp tests
	$(BIN)/ruff format --check pongexp tests
	$(BIN)/lint-imports
	$(BIN)/mypy

# the suite runs in two processes (pytest-xdist; a module whose fixture is costly stays on one
# of them: loadgroup); PYTEST_ARGS="" runs it in one
PYTEST_ARGS ?= -n 2 --dist loadgroup
test: lint
	$(BIN)/pytest -q $(PYTEST_ARGS)

# the edit-test loop: the suite without the tests marked slow (learning, real Pong, grids,
# servers) or postgres, in about 3 minutes on 2 cores; `make test` still runs everything
test-fast: lint
	$(BIN)/pytest -q $(PYTEST_ARGS) -m "not slow and not postgres"

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache
