# lc2: two commands on a fresh machine — `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Keep ROS discovery on this host and away from other runs.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp

.PHONY: venv demo test lint typecheck bench matrix clean

venv: $(STAMP)

# The pins are pyproject.toml's (runtime, the `dev` extra: pytest, ruff ..., and the
# `interfaces` extra: the rosidl generators that build tf2_msgs, which the ROS wheels lack,
# into the venv; about 10 s).
$(STAMP): pyproject.toml setup.py setup.cfg lc2_ros/idl/tf2_msgs/msg/TFMessage.msg
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev,interfaces]'
	$(PY) -m lc2_ros.build_interfaces
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m lc2_ros.demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# mypy on lc2_core, configured in pyproject.toml ([tool.mypy]): about 25 s (0.9 GB) on a clean
# .mypy_cache, under 2 s once it is warm.
typecheck: $(STAMP)
	$(VENV)/bin/mypy

test: $(STAMP) lint typecheck
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m bench.run --out bench/results.json

matrix: $(STAMP)
	$(PY) -m bench.bench_matrix --out out/matrix

clean:
	rm -rf $(VENV) build *.egg-info
