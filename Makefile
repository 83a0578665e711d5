# The interpreter of the venv: the distribution's /usr/bin/python3 when it is 3.11 or newer with venv and its C
# headers (Debian's links libpython statically; a default pyenv build is a shared libpython without profile-guided
# optimisation and ran the door mission 5-14 % slower here: README, "Performance"), else python3 on the PATH.
# `make PY=python3.12 run` chooses another; an existing .venv is kept.
SYSTEM_PY := $(shell /usr/bin/python3 -c 'import ensurepip, os, sys, sysconfig, venv; sys.exit(sys.version_info < (3, 11) or not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' 2>/dev/null && echo /usr/bin/python3)
PY ?= $(if $(SYSTEM_PY),$(SYSTEM_PY),python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv run test bench clean

venv: $(STAMP)

$(STAMP): pyproject.toml setup.py control/_hqp_kernels.pyx control/_task_kernels.pyx control/_gait_kernels.pyx planner/_trajectory_kernels.pyx models/_arrays.pxd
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
