# dualtrack: `make demo` runs the main job, `make test` runs the whole suite. Both install first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test demo lint clean system-deps

# After the packages, the decision core's compiled kernels go into numba's cache (seconds the first time,
# a fraction of one after): the first flight then loads them instead of compiling (docs/companion.md).
install: system-deps $(STAMP)
	@$(BIN)/python -m flight --warm-up

system-deps:
	@./deploy/install-system-deps.sh

# Re-installs only when the project's dependencies change.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -e '.[sim,train,dev,cluster,ros,ouster]'
	touch $(STAMP)

# The layers (docs/DESIGN.md, "Layers") are checked before any test runs: lint-imports reads pyproject.toml.
test: install
	$(BIN)/ruff check flight perception policies sitl tests
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -p no:dash -q

# Flies missions/five_obstacles.yaml end to end (the SITL and the flight process, over MAVLink; the JSBSim
# vehicle, or `make demo FDM=simple`) and says
# where the log, the plot and the metrics are. A mission that is flown but fails (exit 1: the shipped
# policies may not reach this goal yet) is reported, not a make error; bad input or a broken run (exit 2,
# anything else) is.
FDM ?= jsbsim
demo: install
	rm -rf runs/demo
	@rc=0; $(BIN)/dualtrack fly missions/five_obstacles.yaml --fdm $(FDM) --out runs/demo || rc=$$?; \
	case $$rc in \
	0) echo "demo: five_obstacles flown to its goal" ;; \
	1) echo "demo: five_obstacles was flown, and the mission FAILED (see above); the make goes on" ;; \
	*) echo "demo: dualtrack fly could not run the demo (exit $$rc)" >&2; exit $$rc ;; \
	esac; \
	echo "demo: log      runs/demo/flight.mcap (replay it: $(BIN)/dualtrack replay runs/demo/flight.mcap)"; \
	echo "demo: plot     runs/demo/trajectory.png"; \
	echo "demo: metrics  runs/demo/metrics.json"

lint: install
	$(BIN)/ruff check flight perception policies sitl tests
	$(BIN)/lint-imports
	$(BIN)/ruff format --check flight perception policies sitl tests

clean:
	rm -rf $(VENV) runs .pytest_cache .hypothesis
