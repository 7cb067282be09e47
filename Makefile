# ccisac: the two commands a newcomer needs are `make demo` and `make test`.
# Both create .venv on first use (make setup: idempotent, installs the exact pins).

PYTHON   ?= python3.11
VENV     ?= .venv
PKGS     := ros_ws/src/ccisac_msgs_py ros_ws/src/ccisac_camera ros_ws/src/ccisac_bs ros_ws/src/ccisac_bringup
STAMP    := $(VENV)/.ccisac-setup
PYTEST_ARGS ?=

# The venv prefix is an ament prefix: ros2-run layout, ament index, share/<pkg>/config.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp
export PATH := $(abspath $(VENV))/bin:$(PATH)
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: setup test test-reliability lint demo bench paper lock clean help

help:
	@echo "make demo   - run the CC-ISAC graph (sets up .venv on first use)"
	@echo "make test   - lint (ruff) and the full pytest suite"
	@echo "make test-reliability - only the fault-injection / recovery tests"
	@echo "make bench  - per-stage and end-to-end benchmarks (bench/results.json)"
	@echo "make paper  - the study of the paper's Sec. VI into runs/paper (ARGS=--quick: a few flights)"
	@echo "make setup  - create .venv with the pinned requirements (idempotent)"
	@echo "make lock   - rewrite requirements.lock from the working .venv"

setup: $(STAMP)

$(STAMP): requirements.lock tools/ament_develop.py $(foreach p,$(PKGS),$(p)/setup.py $(p)/setup.cfg $(p)/package.xml $(wildcard $(p)/config/*.yaml $(p)/weights/*))
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11) on PATH"; exit 1; }
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r requirements.lock
	PYTHONWARNINGS=ignore $(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation $(foreach p,$(PKGS),-e $(p))
	$(VENV)/bin/python tools/ament_develop.py $(VENV) $(PKGS)
	@touch $@

lint: setup
	$(VENV)/bin/ruff check .

test: setup lint
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)

test-reliability: setup
	$(VENV)/bin/python -m pytest -m reliability $(PYTEST_ARGS)

demo: setup
	@$(VENV)/bin/ccisac-demo $(ARGS)

bench: setup
	OPENBLAS_NUM_THREADS=1 $(VENV)/bin/python bench/run_bench.py $(ARGS)

paper: setup
	$(VENV)/bin/ccisac-paper --out runs/paper $(ARGS)

lock: setup
	$(VENV)/bin/python -m pip freeze --exclude-editable | tools/filter_lock.sh > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) build install log .pytest_cache .ruff_cache
