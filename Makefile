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

.PHONY: install demo test bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	# torch is pinned exactly (a CPU wheel is cached locally; anything else downloads gigabytes)
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[test]"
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
