# `make demo` and `make test` work on a fresh clone: they create .venv and install what they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# the extra [hf] (timm, transformers) in a venv of its own: timm imports torchvision, which
# installs here only beside torch 2.14.1 (a CUDA build, run on the CPU)
HF_VENV := .venv-hf
HF_STAMP := $(HF_VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	# LIBERO renders offscreen through EGL on Mesa
	ldconfig -p | grep -q libEGL.so.1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	  apt-get install -y -qq libegl1 libegl-mesa0 libgl1 libosmesa6 libglfw3)
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# The CPU build of torch first, so that nothing else pulls a CUDA build.
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev,libero,distributed]'
	touch $(STAMP)

$(HF_STAMP): pyproject.toml
	$(PY) -m venv $(HF_VENV)
	$(HF_VENV)/bin/pip install --quiet --upgrade pip
	$(HF_VENV)/bin/pip install --quiet torch==2.14.1 torchvision==0.29.1
	$(HF_VENV)/bin/pip install --quiet -e '.[dev,hf]'
	touch $(HF_STAMP)

demo: $(STAMP)
	$(BIN)/vlarmor demo --out runs/demo

test: $(STAMP) $(HF_STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/pytest
	$(HF_VENV)/bin/pytest tests/test_openvla.py tests/test_pi0.py tests/test_parallel.py

bench: $(STAMP)
	$(BIN)/python benchmarks/tabletop_speed.py
	$(BIN)/python benchmarks/tabletop_expert.py
	$(BIN)/python benchmarks/clean_fr.py --policies tiny-ar
	$(BIN)/python benchmarks/attacks.py

clean:
	rm -rf $(VENV) $(HF_VENV) runs
