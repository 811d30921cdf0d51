# fedgrasp — set-up, tests, demo and benchmarks. Everything runs from .venv.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TORCH_VERSION := 2.13.0
# Developer checkouts have the YCB test objects beside them; users fetch theirs (scenarios fetch-ycb).
YCB_ROOT ?= $(firstword $(FEDGRASP_YCB_ROOT) $(wildcard ../shared/assets/ycb))

.PHONY: install nginx lint test test-fast demo bench bench-smoke paper-check small convergence privacy bandwidth clean

install: $(STAMP) nginx

# the server's public port is an nginx proxy (server/proxy.py): Debian's binary, unpacked, when none is installed
nginx: $(STAMP)
	sh deploy/nginx.sh $(VENV)/bin

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==$(TORCH_VERSION)
	$(PY) -m pip install -q -e '.[test,lint]'
	touch $(STAMP)

# Style, formatting, the layers of ARCHITECTURE.md (import-linter contracts in pyproject.toml) and types (mypy).
lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/mypy

# One pytest-xdist worker per usable core, each pinned to it, whole files longest first (tests/suite_order.py).
TEST_WORKERS ?= $(shell nproc)
PARALLEL := -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder

test: install
	$(PY) -m pytest -q $(PARALLEL)

# The edit loop's tier: everything but the tests marked slow (78 s on 2 idle cores before every bench got its
# smoke run here, which added about 90 s on busy cores: tests/test_bench_smoke.py)
test-fast: install
	$(PY) -m pytest -q $(PARALLEL) -m "not slow"

# The tiny pool / pool-fed / fed comparison into runs/demo (resumes an interrupted one); prints the report's tables.
# Online, LPIPS's AlexNet is fetched first (the tiny ViT is not the thesis's ViT-B/16, so none is needed)
# and the YCB objects when missing; offline, the demo runs without LPIPS and says so.
demo: install
	$(VENV)/bin/fedgrasp weights lpips-alexnet || echo "demo: going on without LPIPS's AlexNet"
	$(VENV)/bin/fedgrasp demo --run-dir runs/demo $(if $(YCB_ROOT),--ycb-root $(YCB_ROOT))

# The sized small comparison (README "Results"), run inside the repository across sessions: its run
# directory is $(SMALL_RUN); this resumes what is committed there (a fresh clone renders the datasets
# again and checks them against the run's hashes), runs in the background, and commits the run
# directory every 15 minutes and at each stage's end (`fedgrasp long-run`). Progress: git log -- $(SMALL_RUN).
# Its first 120 prism-simple scenes were too few (the report's sizing: 431 paired objects for a 0.10
# difference, 305 had); its evaluations were grown with new scenes to the preset's 180 now.
SMALL_RUN := docs/results/small/comparison
small: install
	mkdir -p runs
	nohup $(VENV)/bin/fedgrasp long-run --run-dir $(SMALL_RUN) --label "small comparison" -- \
		compare --preset small --run-dir $(SMALL_RUN) --resume --policy-config small-dgrasp-1v-pruned \
		$(if $(YCB_ROOT),--ycb-root $(YCB_ROOT)) > runs/small-comparison.log 2>&1 &
	@echo "small: running in the background (log: runs/small-comparison.log, the study's own: $(SMALL_RUN)/run.log)"

# What federation costs over rounds at small (README "What federation costs over rounds"): budgets of
# 10, 20 and 40 rounds branched from trunks, on the comparison's data and reusing its 10-round models,
# so it starts once `make small` has finished; in the repository and committed as it goes, like it.
CONVERGENCE_RUN := docs/results/small/convergence
convergence: install
	mkdir -p runs
	nohup $(VENV)/bin/fedgrasp long-run --run-dir $(CONVERGENCE_RUN) --label "small convergence" -- \
		study convergence --preset small --run-dir $(CONVERGENCE_RUN) --resume --data-from $(SMALL_RUN) \
		--vit-weights none $(if $(YCB_ROOT),--ycb-root $(YCB_ROOT)) > runs/small-convergence.log 2>&1 &
	@echo "convergence: running in the background (log: runs/small-convergence.log)"

# What a site's update gives away and what it costs to send, at small (README "What a site's update gives
# away"): central DP at several noise levels, and fed's update codecs; on the comparison's data, reusing
# its models for the points without DP or codec; in the repository and committed as they go, like it.
PRIVACY_RUN := docs/results/small/privacy
BANDWIDTH_RUN := docs/results/small/bandwidth
privacy: install
	mkdir -p runs
	nohup $(VENV)/bin/fedgrasp long-run --run-dir $(PRIVACY_RUN) --label "small privacy" -- \
		study privacy --preset small --run-dir $(PRIVACY_RUN) --resume --data-from $(SMALL_RUN) \
		--vit-weights none $(if $(YCB_ROOT),--ycb-root $(YCB_ROOT)) > runs/small-privacy.log 2>&1 &
	@echo "privacy: running in the background (log: runs/small-privacy.log)"

bandwidth: install
	mkdir -p runs
	nohup $(VENV)/bin/fedgrasp long-run --run-dir $(BANDWIDTH_RUN) --label "small bandwidth" -- \
		study bandwidth --preset small --run-dir $(BANDWIDTH_RUN) --resume --data-from $(SMALL_RUN) \
		--vit-weights none $(if $(YCB_ROOT),--ycb-root $(YCB_ROOT)) > runs/small-bandwidth.log 2>&1 &
	@echo "bandwidth: running in the background (log: runs/small-bandwidth.log)"

bench: install
	$(PY) -m pytest -q -s tests/bench -o python_files='bench_*.py'

# Every bench once at tiny (tests/test_bench_smoke.py, no timing asserted): make test-fast runs them all but the
# federation bench's, marked slow (its SuperLink, SuperNodes and ClientApp processes take minutes even at tiny)
bench-smoke: install
	FEDGRASP_BENCH_SMOKE_ALL=1 $(PY) -m pytest -q tests/test_bench_smoke.py

# One backbone, readout and policy step of the paper preset on CUDA, measured (a few minutes on a GPU):
# seconds, peak memory, FLOPs per step, and whether each moved its weights (README "Scale").
paper-check: install
	$(VENV)/bin/fedgrasp scale-check --preset paper --device cuda --compile auto --candidates 2048 --nerf-batch 8 --grasp-batch 16 --out paper-check.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
