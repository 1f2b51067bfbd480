# Every target sets up its own virtual environment first (.venv), so a fresh
# clone needs only python3 (>= 3.11) and make.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= out/demo

.PHONY: demo test test-fast bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/hapbridge demo --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -q

# the suite without the end-to-end runs marked slow (two processes, network namespaces,
# long scenario reproductions): for the edit-test cycle; CI runs `make test`
test-fast: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadfile -q -m "not slow"

bench: $(STAMP)
	$(PY) -m bench.run

clean:
	rm -rf $(VENV) out build *.egg-info
