# The two commands of the README.  Each sets up .venv first if it is missing or stale.
VENV := .venv
export MUJOCO_GL ?= egl
TASK ?= pull-drawer

.PHONY: run test bench setup
run: $(VENV)/.installed
	$(VENV)/bin/egoshot run --task $(TASK) --preset quick

test: $(VENV)/.installed
	$(VENV)/bin/python -m pytest -n 2 -q

bench: $(VENV)/.installed
	$(VENV)/bin/python benchmarks/sim_speed.py

setup $(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
