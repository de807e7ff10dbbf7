# Two commands on a fresh machine:  `make serve` (the service, CPU, shipped weights)  and  `make test`.
# Each creates the virtual environment it needs in .venv on first use (`make install` does only that).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# torch is installed first, on its own: TORCH is the requirement, TORCH_INDEX_URL the index it is taken from.
# Empty TORCH_INDEX_URL = pip's configured indexes. On a stock PyPI, Linux x86_64 resolves `torch` to the CUDA build
# (several GB of CUDA libraries); for the CPU build use  make TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# (after `make clean` if .venv exists). GPU images: docker/.
TORCH           ?= torch==2.13.0
TORCH_INDEX_URL ?=
# Where tests and benchmarks read the real data and the third-party reference weights (the library itself never
# guesses a data path); a value already in the environment wins.
export GLFEAT_DATA           ?= $(abspath ../shared/data)
export GLFEAT_SHARED_WEIGHTS ?= $(abspath ../shared/weights)
STAMP  := $(VENV)/.installed

.PHONY: install serve test lint format bench gpu-check clean

$(STAMP): pyproject.toml contract/pyproject.toml service/pyproject.toml clients/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(if $(TORCH_INDEX_URL),--index-url "$(TORCH_INDEX_URL)") "$(TORCH)"
	$(BIN)/python -m pip install -q -e contract/ -e ".[test]" -e service/ -e "clients/[sfm,ray,viz]"
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/glfeat serve $(ARGS)

# ARGS goes to pytest after the configured addopts (-m 'not slow'), so  make test ARGS="-m slow"  selects the slow
# tests and  make test ARGS="tests/test_docs.py -x"  narrows the run.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP)
	$(BIN)/python bench/extract_speed.py $(ARGS)

# On a machine with a CUDA device: equality, throughput, the served figures and memory in one run (about 6 minutes);
# writes gpu-check/gpu_check.json and gpu-check/gpu_check.md. Where torch is installed but no .venv can be made (no
# package index), bench/gpu_check_device.sh runs it with the wheels bench/device_wheels.py saved (docs/development.md).
gpu-check: $(STAMP)
	$(BIN)/python bench/gpu_check.py --out gpu-check $(ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
