# The README's two commands: `make demo` and `make test`. Both build .venv from nothing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
TSTAMP := $(VENV)/.installed-test

.PHONY: demo test bench clean install

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[sim]'
	touch $@

$(TSTAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[test]'
	touch $@ $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/lasersteer demo --out out/demo

# Two workers: the suite's runs are single-threaded simulations (one core each), and CI has two.
TEST_WORKERS ?= 2

test: $(TSTAMP)
	$(PY) -m pytest -n $(TEST_WORKERS)

bench: $(TSTAMP)
	$(PY) -m pip install -q -e '.[all]'
	$(PY) benchmarks/bench_order.py
	$(PY) benchmarks/bench_patterns.py
	$(PY) benchmarks/bench_dose.py
	$(PY) benchmarks/bench_vision.py
	$(PY) benchmarks/bench_spot.py
	$(PY) benchmarks/bench_spot.py --colour green
	$(VENV)/bin/lasersteer bench --trials 10 --out out/bench_detection
	$(VENV)/bin/lasersteer bench --trials 10 --regions-from truth --out out/bench_truth
	$(PY) benchmarks/bench_family.py --seeds 4400-4599 --out out/family
	$(PY) benchmarks/bench_faults.py
	$(PY) benchmarks/bench_faults.py --interlock
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unshare -rn sh -c 'ip link set lo up; $(PY) benchmarks/bench_ros.py --free-running'
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unshare -rn sh -c 'ip link set lo up; $(PY) benchmarks/bench_ros_transport.py'

clean:
	rm -rf $(VENV) out build src/*.egg-info
