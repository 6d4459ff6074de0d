# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Both set everything up first (idempotent): system packages for headless MuJoCo
# rendering and telemetry checks, the virtualenv in .venv/, the Python packages.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYS_PKGS := libosmesa6 ffmpeg
export MUJOCO_GL ?= osmesa
export UMI_DATA ?= $(CURDIR)/umi_data
export DAGSTER_HOME ?= $(UMI_DATA)/dagster_home

.PHONY: setup system-packages demo test lint clean-data

setup: system-packages $(STAMP)

system-packages:
	@missing=""; for p in $(SYS_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" -ne 0 ] && SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[test]"
	@touch $(STAMP)

demo: setup
	$(BIN)/umi synth --task cup_arrangement --scene demo_cup --demos 8 --seed 0 --overwrite
	$(BIN)/umi run demo_cup
	$(BIN)/umi sql "SELECT role, count(*) AS videos FROM videos WHERE scene = 'demo_cup' GROUP BY role ORDER BY role"
	$(BIN)/umi sql "SELECT file_name, tracked, inertial, lost, round(kept_fraction, 4) AS kept FROM localization WHERE scene = 'demo_cup' ORDER BY file_name"
	$(BIN)/umi sql "SELECT episode_id, valid, round(duration_s, 1) AS seconds, n_steps, feasible_ur5e, feasible_franka, left(coalesce(reject_reason, infeasible_reason_ur5e, infeasible_reason_franka, ''), 100) AS why FROM episodes WHERE scene = 'demo_cup' ORDER BY episode_id"
	$(BIN)/umi dataset --scene demo_cup
	OMP_NUM_THREADS=2 $(BIN)/umi train --dataset $(UMI_DATA)/artifacts/training_dataset/default --out $(UMI_DATA)/checkpoints/demo_cup --preset small --max-steps 150 --batch-size 16 --warmup-steps 20 --val-every 150 --checkpoint-every 50 --val-fraction 0.125 --no-progress
	$(BIN)/umi calibrate-latency --robot ur5e
	$(BIN)/umi calibrate-latency --robot franka
	$(BIN)/umi evaluate --checkpoint demo_cup --task cup_arrangement --robot ur5e --robot franka --episodes 3

test: setup lint
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check umi_ops pipelines deploy tests benchmarks
	$(BIN)/mypy

clean-data:
	rm -rf $(UMI_DATA)
