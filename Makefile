# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Everything installs into .venv with the pinned versions of constraints.txt (CPU torch 2.13.0).
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: install test demo benchmark clean

install: $(VENV)/.installed

$(VENV)/.installed: setup.py pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first, pinned: an unpinned torch pulls a multi-GB CUDA build
	$(PIP) install -q -c constraints.txt torch==2.13.0
	$(PIP) install -q -c constraints.txt -e ".[tests,plots,mujoco,zoo,benchmarks]"
	touch $@

test: install
	$(PY) -m ruff check .
	$(PY) -m pytest -q -n 2 tests

demo: install
	$(PY) examples/train_navigation.py --dataset navigation/noisy-v1 --save coql_nav

benchmark: install
	$(PY) benchmarks/update_speed.py

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache
