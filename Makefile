# dualtrack: `make demo` runs the main job, `make test` runs the whole suite. Both install first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test demo lint clean system-deps

install: system-deps $(STAMP)

system-deps:
	@./deploy/install-system-deps.sh

# Re-installs only when the project's dependencies change.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[train,dev]'
	touch $(STAMP)

test: install
	$(BIN)/ruff check flight perception policies sitl tests
	$(BIN)/python -m pytest -p no:dash -q

demo: install
	$(BIN)/dualtrack show missions/five_obstacles.yaml --out runs/demo/five_obstacles.png

lint: install
	$(BIN)/ruff check flight perception policies sitl tests
	$(BIN)/ruff format --check flight perception policies sitl tests

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
