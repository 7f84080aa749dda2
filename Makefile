# Two commands on a fresh machine:
#   make demo   set up .venv, then run the appliance's main job on the embedded default
#   make test   set up .venv, then run the whole test suite
# make install alone sets up (idempotent: re-runs pip only when pyproject.toml changed).

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SHELF  ?= ../shared/datasets/shelf
OUT    ?= out

export ANNY_CACHE_DIR ?= $(CURDIR)/.cache/anny
# Debian packages of the Aravis camera path (libaravis, its introspection data, the fake GigE
# camera the tests use, and what building PyGObject needs)
ARAVIS_DEB := libaravis-0.8-0 gir1.2-aravis-0.8 aravis-tools libcairo2-dev libgirepository1.0-dev

.PHONY: install models demo test bench clean

install: $(STAMP) models

# inference models: the mediapipe wheel's .tflite files -> ONNX, checked, under .cache/models;
# run every time (idempotent, ~0.5 s when up to date): a checkout whose conversion changed
# gets its models converted again without a new virtual environment
models: $(STAMP)
	$(BIN)/appliance models install

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	# torch is pinned exactly (a CPU wheel is cached locally; anything else downloads gigabytes)
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	# Aravis (GigE / USB3 Vision cameras): Debian packages when root with apt, else the command to run
	@if dpkg -s $(ARAVIS_DEB) >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(ARAVIS_DEB)) >/dev/null \
	    || echo "make install: apt-get could not install $(ARAVIS_DEB) (Aravis cameras unavailable)"; \
	else echo "make install: for Aravis cameras run: sudo apt-get install -y $(ARAVIS_DEB) && rm -f $(STAMP) && make install"; fi
	# PyGObject for Aravis (optional extra), where the system libraries to build it are present
	@if pkg-config --exists gobject-introspection-1.0 cairo 2>/dev/null; then \
	  $(BIN)/python -m pip install --quiet -e ".[test,aravis]"; \
	else echo "make install: no gobject-introspection/cairo dev files: Aravis (PyGObject) skipped"; fi
	# body-model cache (anny, ~1-2 min the first time) and compiled kernels (numba)
	$(BIN)/appliance warmup
	touch $(STAMP)

demo: install
	mkdir -p $(OUT)
	$(BIN)/appliance demo --out $(OUT)

test: install
	$(BIN)/python -m pytest -q

bench: install
	$(BIN)/appliance bench association --dataset $(SHELF)

clean:
	rm -rf $(VENV) $(OUT) .cache
