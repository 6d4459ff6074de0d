# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Both set everything up first (idempotent): system packages for headless MuJoCo
# rendering and telemetry checks, the virtualenv in .venv/, the Python packages.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYS_PKGS := libosmesa6 ffmpeg postgresql
export MUJOCO_GL ?= osmesa
export UMI_DATA ?= $(CURDIR)/umi_data
export DAGSTER_HOME ?= $(UMI_DATA)/dagster_home

.PHONY: setup system-packages demo policy test test-fast lint clean-data check-exports

setup: system-packages $(STAMP)
	@test -f $(DAGSTER_HOME)/dagster.yaml || $(BIN)/python -c "from pathlib import Path; from pipelines.run import instance_for; instance_for(Path('$(UMI_DATA)')).dispose()"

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
	OMP_NUM_THREADS=2 $(BIN)/umi train --dataset $(UMI_DATA)/artifacts/training_dataset/default --out $(UMI_DATA)/checkpoints/demo_cup --preset small --max-steps 150 --batch-size 16 --warmup-steps 20 --val-every 150 --checkpoint-every 50 --val-fraction 0.125
	$(BIN)/umi calibrate-latency --robot ur5e
	$(BIN)/umi calibrate-latency --robot franka
	$(BIN)/umi evaluate --checkpoint demo_cup --task cup_arrangement --robot ur5e --robot franka --episodes 3

# The CPU recipe (README "A policy that does the task"): virtual cup demonstrations -> pipeline -> dataset ->
# training -> closed-loop deployment on both arms from held-out seeds. Each stage is skipped when its output
# exists; training resumes from its last checkpoint. Everything lands in $(UMI_DATA).
RECIPE_SCENE ?= cup_recipe
RECIPE_DEMOS ?= 64
RECIPE_STEPS ?= 4000
RECIPE_EVAL_SEED ?= 1000
RECIPE_EPISODES ?= 20
RECIPE_DATASET := $(UMI_DATA)/artifacts/training_dataset/$(RECIPE_SCENE)
RECIPE_CKPT := $(UMI_DATA)/checkpoints/$(RECIPE_SCENE)

policy: setup
	@test -f $(UMI_DATA)/sessions/$(RECIPE_SCENE)/COPY_COMPLETE || \
	  $(BIN)/umi synth --task cup_arrangement --scene $(RECIPE_SCENE) --demos $(RECIPE_DEMOS) --seed 7 \
	    --width 320 --height 240 --no-contact-sheet
	@test -f $(UMI_DATA)/artifacts/filtered_episodes/$(RECIPE_SCENE)/episodes.parquet || $(BIN)/umi run $(RECIPE_SCENE)
	@test -f $(RECIPE_DATASET)/dataset_info.json || \
	  $(BIN)/umi dataset --scene $(RECIPE_SCENE) --name $(RECIPE_SCENE) --image-size 128
	OMP_NUM_THREADS=2 $(BIN)/umi train --dataset $(RECIPE_DATASET) --out $(RECIPE_CKPT) --preset cpu \
	  --max-steps $(RECIPE_STEPS) --batch-size 32 --lr 1e-3 --noise-samples 4 --warmup-steps 200 --val-every 1000 \
	  --checkpoint-every 100 --val-fraction 0.1 --snapshot-every 1000
	@for r in ur5e franka; do test -f $(UMI_DATA)/calibration/latency_$$r.json || $(BIN)/umi calibrate-latency --robot $$r; done
	@for r in ur5e franka; do \
	  OMP_NUM_THREADS=1 $(BIN)/umi deploy --policy $(RECIPE_CKPT) --robot $$r --task cup_arrangement \
	    --episodes $(RECIPE_EPISODES) --seed $(RECIPE_EVAL_SEED) --out $(RECIPE_CKPT)/eval_$$r || exit 1; done

test: setup lint
	$(BIN)/python -m pytest -q --durations=15

# The fast lane (under 3 minutes): no rendered virtual session, no end-to-end run, nothing marked slow.
test-fast: setup
	$(BIN)/python -m pytest -q -m "not render and not e2e and not slow" --durations=10

lint: setup
	$(BIN)/ruff check umi_ops pipelines deploy tests benchmarks
	$(BIN)/mypy

# Optional (README "Use the data elsewhere"): read an export with the real upstream readers, in a separate
# virtualenv .venv-exports/ (never .venv): LeRobot's LeRobotDataset on lerobot/, and UMI's ReplayBuffer and
# UmiDataset on replay_buffer.zarr.zip when UMI_SRC points at a checkout of UMI (not on PyPI), else zarr 2's
# ZipStore alone. lerobot 0.4.4 declares torch<2.11 but its dataset reader runs on this torch, so it goes in
# with --no-deps beside the packages that reader imports (the versions within its declared ranges); the last
# line adds what UMI's UmiDataset imports (zarr 2, numcodecs, imagecodecs, scipy, threadpoolctl, tqdm, filelock).
# Not part of `make test` or CI. Rebuild the environment with `rm -rf .venv-exports`.
EXPORTS_VENV := .venv-exports
EXPORTS_STAMP := $(EXPORTS_VENV)/.installed
EXPORTS_DATASET ?= $(UMI_DATA)/artifacts/training_dataset/default
EXPORTS_TORCH := torch==2.14.1 torchvision==0.29.1 torchcodec==0.14.0
EXPORTS_LEROBOT := lerobot==0.4.4
EXPORTS_PKGS := datasets==4.8.5 huggingface-hub==0.35.3 accelerate==1.16.0 av==15.1.0 packaging==25.0 \
  numpy==2.4.6 pandas==3.1.2 pyarrow==26.0.1 pillow==13.0.0 fsspec==2026.2.0 \
  zarr==2.18.7 numcodecs==0.15.2 imagecodecs==2026.3.6 scipy==1.17.1 threadpoolctl==3.8.0 tqdm==4.70.2 filelock==4.7.0

$(EXPORTS_STAMP):
	@test -x $(EXPORTS_VENV)/bin/python || $(PYTHON) -m venv $(EXPORTS_VENV)
	$(EXPORTS_VENV)/bin/python -m pip install -q --upgrade pip
	$(EXPORTS_VENV)/bin/python -m pip install -q $(EXPORTS_TORCH) $(EXPORTS_PKGS)
	$(EXPORTS_VENV)/bin/python -m pip install -q --no-deps $(EXPORTS_LEROBOT)
	@touch $(EXPORTS_STAMP)

check-exports: system-packages $(EXPORTS_STAMP)
	HF_HUB_OFFLINE=1 $(EXPORTS_VENV)/bin/python benchmarks/check_exports.py --dataset $(EXPORTS_DATASET)

clean-data:
	rm -rf $(UMI_DATA)
