# linescout — two commands: `make demo` and `make test`. Both set up a fresh Debian 12 machine first
# (idempotent: only what is missing is installed).

SHELL := /bin/bash
# Build: pkg-config libopencv-dev clang libclang-dev. Test data: opencv-doc. Serial tests: socat.
# Report checks: poppler-utils chromium fonts-dejavu-core. Window tests: xvfb + Mesa GL + imagemagick.
# Video tests: GStreamer (x264enc from -ugly, avdec_h264 from -libav).
APT_PACKAGES := pkg-config libopencv-dev clang libclang-dev opencv-doc socat \
  poppler-utils chromium fonts-dejavu-core \
  xvfb libgl1-mesa-dri libegl1 libegl-mesa0 libgl1 libxkbcommon-x11-0 imagemagick x11-utils \
  gstreamer1.0-tools gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-bad \
  gstreamer1.0-plugins-ugly gstreamer1.0-libav xdotool
VENV := .venv
PY := $(VENV)/bin/python
PY_PACKAGES := pymavlink==2.4.49 pyserial==3.5
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
CARGO ?= cargo

.PHONY: demo test setup apt venv ort build clean-demo

demo: setup build
	./target/release/linescout demo

test: setup
	$(CARGO) test --release
	$(CARGO) clippy --release --all-targets -- -D warnings
	$(CARGO) fmt --check

setup: apt venv ort

# ONNX Runtime for the tree detector (ort load-dynamic): the PyPI wheel's shared library, no download at
# build or run time. Override the path with LINESCOUT_ORT_LIB or --ort-lib.
ORT_DIR := .ort
ORT_LIB := $(ORT_DIR)/onnxruntime/capi/libonnxruntime.so.1.31.1
ort: $(ORT_LIB)
$(ORT_LIB): $(VENV)/.ok
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --target $(ORT_DIR) onnxruntime==1.31.1

# Install only the Debian packages that are missing.
apt:
	@missing=""; for p in $(APT_PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	else echo "apt packages present"; fi

# Python tools for the tests (simulated vehicle over MAVLink, tlog checks).
venv: $(VENV)/.ok
$(VENV)/.ok: Makefile
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check $(PY_PACKAGES)
	touch $@

build:
	$(CARGO) build --release
