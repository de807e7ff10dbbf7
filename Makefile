# Two commands on a fresh machine:  `make serve` (the service, CPU, bundled weights)  and  `make test`.
# Each creates the virtual environment it needs in .venv on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# The CPU build of torch; a plain `torch` requirement would pull a multi-GB CUDA build. GPU images: docker/.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: install serve test lint format bench clean

$(STAMP): pyproject.toml contract/pyproject.toml service/pyproject.toml clients/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e contract/ -e ".[test]" -e service/ -e "clients/[sfm]"
	touch $(STAMP)

install: $(STAMP)

serve: $(STAMP)
	$(BIN)/glfeat serve $(ARGS)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP)
	$(BIN)/python bench/extract_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
