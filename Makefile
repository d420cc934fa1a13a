# vift_ros: `make demo` runs the default pipeline, `make demo-vio` the VIO on rendered images, `make test` runs the
# test suite. All set up .venv first.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo demo-vio bench clean

setup: $(STAMP)

$(STAMP): requirements-venv.txt requirements-pip.txt setup.py setup.cfg
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	@# vift_render_kitti renders headless with EGL + Mesa llvmpipe: install them where missing (Debian/Ubuntu, as root)
	@ldconfig -p 2>/dev/null | grep -q libEGL_mesa.so.0 || ! command -v apt-get >/dev/null || \
		{ apt-get update -qq && apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1 \
			libgl1-mesa-dri; } || echo 'warning: could not install libegl1/libgl1-mesa-dri (vift_render_kitti)'
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-venv.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

test: setup
	$(PY) -m pytest -q test

demo: setup
	$(PY) -m vift_ros.demo

demo-vio: setup
	$(PY) -m vift_ros.demo --vio

bench: setup
	$(PY) bench/bench_kitti_to_bag.py
	$(VENV)/bin/vift_bench --json out/bench.json

clean:
	rm -rf $(VENV) build install log *.egg-info
