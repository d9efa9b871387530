# Two commands do everything on a fresh machine:
#   make demo   set up, then run the whole pipeline on a small default
#   make test   set up, then run the test suite
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup system-deps demo test typecheck lint clean bench-lerobot

$(STAMP): pyproject.toml
	$(MAKE) system-deps
	# a venv that a missing python3-venv left without pip is made again
	test -x $(PIP) || python3 -m venv --clear $(VENV)
	$(PIP) install -q --upgrade pip
	# torch==2.13.0 first: it is the CPU wheel on local disk; a bare torch would pull CUDA.
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[libero,dev,bench,notebooks,distributed]'
	# robomimic 0.3.0 is the HDF5 baseline loader; its declared deps pull torchvision
	# (which breaks torch 2.13), and SequenceDataset needs none of them.
	$(PIP) install -q --no-deps robomimic==0.3.0
	touch $(STAMP)

setup: $(STAMP)

# ldconfig lives in /sbin, which a non-root user's PATH on Debian lacks
LDCONFIG := PATH="$$PATH:/sbin:/usr/sbin" ldconfig

# Mesa for MuJoCo offscreen rendering on CPU (EGL through llvmpipe, OSMesa as fallback),
# and venv support for python3. Installing needs root: others are told to run it with sudo.
system-deps:
	@if command -v apt-get >/dev/null 2>&1 && { ! $(LDCONFIG) -p | grep -q libEGL_mesa || \
			{ [ ! -x $(PIP) ] && ! python3 -c 'import ensurepip' 2>/dev/null; }; }; then \
		if [ "$$(id -u)" != 0 ]; then \
			echo "Mesa (libEGL_mesa) or python3-venv is missing: run 'sudo make system-deps' once" >&2; \
			exit 1; \
		fi; \
		apt-get update -q && apt-get install -y -q --no-install-recommends \
			libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 libglfw3 python3-venv; \
	fi

demo: $(STAMP)
	$(VENV)/bin/knonik demo --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q

typecheck: $(STAMP)
	$(PY) -m mypy

lint: $(STAMP)
	$(VENV)/bin/ruff check knonik_torchrl tests benchmarks

# LeRobot's loader as a measured peer (benchmarks/bench_lerobot.py). LeRobot 0.4.4 pins
# torch < 2.11, so its side runs in its own venv: torch 2.9.1 + torchvision 0.24.1 (CUDA
# wheels on x86_64, ~8 GB, ~5 min here) and torchcodec 0.9.1 (the last built for torch
# 2.9; it needs FFmpeg's shared libraries). BENCH_ARGS=--quick for a smoke run.
bench-lerobot: $(STAMP)
	@if ! $(LDCONFIG) -p | grep -q 'libavcodec\.so\.'; then \
		if [ "$$(id -u)" != 0 ]; then \
			echo "FFmpeg's shared libraries are missing: run 'sudo apt-get install ffmpeg'" >&2; \
			exit 1; \
		fi; \
		apt-get update -q && apt-get install -y -q --no-install-recommends ffmpeg; fi
	test -x benchmarks/.venv-lerobot/bin/python || python3 -m venv benchmarks/.venv-lerobot
	test -f benchmarks/.venv-lerobot/.installed || ( benchmarks/.venv-lerobot/bin/pip install -q \
		torch==2.9.1 torchvision==0.24.1 torchcodec==0.9.1 lerobot==0.4.4 && \
		touch benchmarks/.venv-lerobot/.installed )
	$(PY) benchmarks/bench_lerobot.py --lerobot-python benchmarks/.venv-lerobot/bin/python $(BENCH_ARGS)

clean:
	rm -rf runs .pytest_cache .mypy_cache
