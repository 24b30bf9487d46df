# Two commands set everything up on a fresh machine: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/default
DEBS := iproute2 tmux openssl cmake g++ make
# The ROS 2 venv (PyPI's ros-* wheels, colcon) that builds ros2/rig_msgs and decodes with rclpy: tests/test_ros2_colcon.py.
ROS2ENV := .ros2env
ROS2STAMP := $(ROS2ENV)/.installed

.PHONY: setup run test test-faults test-ros2 ros2-env ros2-build lint bench docs clean system-deps bytecode

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	-@$(BIN)/rerun analytics disable >/dev/null 2>&1
	@touch $(STAMP)

# Debian packages used by the tests (multi-host namespaces, terminal tools, TLS test certificates); installed when missing.
system-deps:
	@missing=""; for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	  else echo "missing Debian packages:$$missing (run as root or install them)"; fi; \
	fi

$(ROS2STAMP): ros2/requirements.txt ros2/fix_wheel_cmake_paths.py
	@test -x $(ROS2ENV)/bin/python || $(PY) -m venv $(ROS2ENV)
	$(ROS2ENV)/bin/python -m pip install -q --upgrade pip
	$(ROS2ENV)/bin/python -m pip install -q -r ros2/requirements.txt
	$(ROS2ENV)/bin/python ros2/fix_wheel_cmake_paths.py
	@touch $(ROS2STAMP)

# colcon build of ros2/rig_msgs, once per definition (cached in the ROS venv): set-up, not test time.
ros2-build: $(ROS2STAMP) system-deps $(STAMP)
	$(BIN)/python -m tests.ros2_build $(ROS2ENV)

# The rig's own modules byte-compiled ahead (skips what is current): an environment with
# PYTHONDONTWRITEBYTECODE=1 otherwise compiles them from source in every process it starts.
bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 protocol rig services >/dev/null

setup: $(STAMP) system-deps bytecode

ros2-env: ros2-build

run: setup
	$(BIN)/rig up --out $(OUT)

test: setup ros2-env
	$(BIN)/ruff check .
	$(BIN)/mypy
	RIG_ROS2_ENV=$(ROS2ENV) $(BIN)/pytest -q -m "not faults and not unsteady"

# Only the ROS 2 package's tests: its definitions, its colcon build, rclpy decoding a recording.
test-ros2: setup ros2-env
	RIG_ROS2_ENV=$(ROS2ENV) $(BIN)/pytest -q tests/test_ros2_package.py tests/test_ros2_colcon.py

# The real-time fault campaign of docs/reliability.md (kill -9 each service, SIGSTOP, recorder kill, link cut).
test-faults: setup
	$(BIN)/pytest -q -m "faults or unsteady"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

bench: setup
	$(BIN)/python bench/run_all.py

docs: setup
	$(BIN)/rig docs

clean:
	rm -rf runs .pytest_cache .ruff_cache
