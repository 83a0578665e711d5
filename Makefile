PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv run test bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml setup.py control/_hqp_kernels.pyx
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

run: venv
	$(BIN)/quadmanip run

test: venv
	MUJOCO_GL=egl $(BIN)/python -m pytest -q -p no:cacheprovider

bench: venv
	$(BIN)/quadmanip bench

clean:
	rm -rf $(VENV) *.egg-info
