# helijax — every target is listed by `make help` (the '##' comments below).
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
export JAX_PLATFORMS ?= cpu

# Knobs (comments on their own lines: a trailing comment would put spaces into the value).
# CONFIG: experiment config, paper | tiny.  SEED: the run's seed.
# DATA: a dataset directory (default: the simulator's, generated on demand).
# RECIPE: ReLU training recipe for reproduce, fast | paper.  OUT: where reports go.
CONFIG ?= paper
SEED   ?= 0
DATA   ?=
RECIPE ?= fast
OUT    ?= reports
# OVERWRITE=1 replaces an earlier report or sweep result of the same run.
OVERWRITE ?=
# SET: study-config overrides for reproduce, space-separated PATH=VALUE (helijax reproduce --print-config lists them).
SET ?=
# make mpc: RUNS, fitted run directories (default: Linear Accel, Quadratic Lag and every trained model of the make reproduce report of this
# CONFIG/RECIPE/SEED under OUT); TASK, tasks to fly (default: the full set); REPLAN, solves per second (10 | 50).
REPORT_RUNS = $(firstword $(wildcard $(OUT)/*-$(CONFIG)-$(RECIPE)-seed$(SEED)/runs))
RUNS ?= $(if $(REPORT_RUNS),$(addprefix $(REPORT_RUNS)/,linear-accel quadratic-lag relu-net relu-net-ms relu-deep relu-deep-multistep mlp))
TASK ?=
REPLAN ?=
# make bench: RELU_RUN, a fitted relu-net run to compress and time (default: the make reproduce report's, if any;
# else the benchmark fits a short one).
RELU_RUN ?= $(if $(REPORT_RUNS),$(wildcard $(REPORT_RUNS)/relu-net))

.DEFAULT_GOAL := help
.PHONY: help setup test lint bench reproduce simulate sweep-hidden-units sweep-horizon ablate-init sweep-depth generality mpc mpc-diagnosis clean

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-20s %s\n", $$1, $$2}'

setup: ## create .venv and install helijax with its pinned dependencies (-e .[dev])
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install pip==26.3
	$(VENV)/bin/pip install -c .ci/constraints.txt -e '.[dev]'

test: ## run the test suite on the CPU (what CI runs)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

lint: ## ruff over the package, experiments and tests
	$(VENV)/bin/ruff check helijax experiments tests

bench: ## speed/memory and time-to-accuracy benchmarks, JSON + figure under bench/ (RELU_RUN=run: the relu-net to compress and time)
	$(PY) -m experiments.bench --out bench $(if $(RELU_RUN),--relu-run $(RELU_RUN)) $(if $(OVERWRITE),--overwrite)

simulate: ## generate the simulator data set (CONFIG=paper|tiny, SEED) into the cache under data/ (reproduce imports it from there)
	$(VENV)/bin/helijax simulate --preset $(CONFIG) --seed $(SEED)

reproduce: ## the paper's whole study -> reports/<run>/, reusing the stages kept in store/ (DATA=dir to use imported logs, RECIPE=fast|paper, SET="path=value ...")
	$(VENV)/bin/helijax reproduce --config $(CONFIG) --seed $(SEED) --recipe $(RECIPE) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite) $(foreach s,$(SET),--set $(s))

sweep-hidden-units: ## ReLU train/validation RMS against N (paper Fig. 6)
	$(PY) -m experiments.sweep_hidden_units --config $(CONFIG) --seed $(SEED) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite)

sweep-horizon: ## lag models and ReLU against the horizon H
	$(PY) -m experiments.sweep_horizon --config $(CONFIG) --seed $(SEED) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite)

ablate-init: ## gaussian vs exemplar initialisation (paper Section V-C, Fig. 4)
	$(PY) -m experiments.ablate_init --config $(CONFIG) --seed $(SEED) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite)

sweep-depth: ## beyond the paper: relu-deep depth/heads/training and K-step fine-tunes, with rollouts
	$(PY) -m experiments.sweep_depth --config $(CONFIG) --seed $(SEED) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite)

generality: ## beyond the paper: every model and the generic MLP on each airframe and on 6/25/100 % of the data
	$(PY) -m experiments.generality --config $(CONFIG) --seed $(SEED) --out $(OUT) $(if $(DATA),--data $(DATA)) $(if $(OVERWRITE),--overwrite)

mpc: ## MPC in the loop, full aerobatic task set (RUNS=, TASK=, REPLAN=) -> OUT/mpc-<config>-seed<S>/
	@test -n "$(RUNS)" || { echo "make mpc: no RUNS and no make reproduce report under $(OUT)/ for CONFIG=$(CONFIG); run make reproduce first or pass RUNS=\"run ...\"" >&2; exit 2; }
	$(VENV)/bin/helijax mpc $(RUNS) --config $(CONFIG) --seed $(SEED) --out $(OUT)/mpc-$(CONFIG)-seed$(SEED) $(if $(TASK),--task $(TASK)) $(if $(REPLAN),--replan-hz $(REPLAN)) $(if $(OVERWRITE),--overwrite)

mpc-diagnosis: ## why MPC loses flights: each model's stick rates against its data, its f along a lost flight (RUNS=) -> OUT/mpc-diagnosis-seed<S>/
	@test -n "$(RUNS)" || { echo "make mpc-diagnosis: no RUNS and no make reproduce report under $(OUT)/ for CONFIG=$(CONFIG); run make reproduce first or pass RUNS=\"run ...\"" >&2; exit 2; }
	$(PY) -m experiments.mpc_diagnosis $(RUNS) --seed $(SEED) --out $(OUT)/mpc-diagnosis-seed$(SEED) $(if $(OVERWRITE),--overwrite)

clean: ## remove generated data, the stage store, runs, reports and benchmark results
	rm -rf data store runs reports bench .pytest_cache
