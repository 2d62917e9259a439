# DDS discovery stays on this machine (the workplace forbids multicast out of eth0) and every make
# run gets a domain of its own (20..99 from make's shell's pid, as ros_env.use_local_discovery
# picks one), so two test runs on one machine do not receive each other's messages; every rclpy
# process started from here inherits these.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ifeq ($(origin ROS_DOMAIN_ID),undefined)
ROS_DOMAIN_ID := $(shell echo $$((20 + $$$$ % 80)))
endif
export ROS_DOMAIN_ID
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp

PYTHON ?= python3
TORCH_INDEX ?=
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.stereowide-installed

.PHONY: venv install test demo bench clean

venv: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# the CPU build of torch first; the package's range then installs nothing more.  From
	# public PyPI the Linux x86-64 wheel is the CUDA build: there pass
	# TORCH_INDEX=--index-url=https://download.pytorch.org/whl/cpu
	$(PY) -m pip install -q 'torch==2.13.0' $(TORCH_INDEX)
	$(PY) -m pip install -q '.[ros,test]'
	touch $@

# the package itself is reinstalled on every run (2 s) so that the installed executables
# (<prefix>/lib/stereowide_ros/node) always run the code under test
install: $(STAMP)
	$(PY) -m pip install -q --no-deps --force-reinstall . && rm -rf build *.egg-info

test: install
	AMENT_PREFIX_PATH=$(abspath $(VENV)) $(PY) -m pytest -q test

demo: install
	AMENT_PREFIX_PATH=$(abspath $(VENV)) $(PY) -m stereowide_ros.cli.demo

bench: install
	AMENT_PREFIX_PATH=$(abspath $(VENV)) $(PY) -m benchmarks.bench_inference

clean:
	rm -rf $(VENV) build *.egg-info
