# mrgpd: the two commands of the README (README.md, Quick start).
#   make demo   sets up if needed, then runs a short simulated clutter-removal trial
#   make test   sets up if needed, then runs the test suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow test-ros setup syslibs clean

setup: $(STAMP)

# Reinstall only when the package's requirements change.
$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory syslibs
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install -q -e '.[dev,train]'
	@touch $(STAMP)

# open3d needs these shared libraries; install them when missing and we are root.
syslibs:
	@missing=""; \
	for lib in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libgomp.so.1:libgomp1; do \
	  so=$${lib%%:*}; pkg=$${lib##*:}; \
	  ldconfig -p 2>/dev/null | grep -q "$$so" || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing system libraries:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "warning: missing system libraries for open3d:$$missing (run as root or install them)"; \
	  fi; \
	fi

demo: $(STAMP)
	$(VENV)/bin/mrgpd demo

# Two test processes (idle ones take queued tests from the busy): the suite is mostly independent
# network and simulator tests. Plugins are named, not discovered: open3d's dependency dash
# registers one whose 209 modules pytest would assertion-rewrite on every import of open3d.
PYTEST_PLUGINS = PYTEST_DISABLE_PLUGIN_AUTOLOAD=1 $(PY) -m pytest -p xdist -p _hypothesis_pytestplugin
test: $(STAMP)
	$(PYTEST_PLUGINS) -q -n 2 --dist worksteal

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# The ROS 2 node itself: source a ROS 2 install (rclpy, moveit_msgs) first.
test-ros: $(STAMP)
	$(PY) -m pytest -q -m ros

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
