# Every target sets up its own virtual environment first (.venv), so a fresh
# clone needs only python3 (>= 3.11) and make. The environment is installed from
# requirements.lock (every package pinned, with hashes: the versions CI tests),
# then hapbridge itself without dependencies; `pip check` then proves the lock
# satisfies pyproject.toml. `make lock` regenerates the lock (README).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
LOCK   := requirements.lock
SITE_LOCK := requirements-site.lock
OUT    ?= out/demo
UV     ?= uv

.PHONY: demo test test-fast bench clean venv site lock

venv: $(STAMP)

$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $(STAMP)

# A lab PC's site: what `hapbridge run` needs and nothing more (no Pinocchio, matplotlib
# or pytest: 1.4 GB less), from requirements-site.lock, the subset of requirements.lock
# it needs (the same versions: CI's).
site: $(VENV)/.site

$(VENV)/.site: pyproject.toml $(SITE_LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --require-hashes -r $(SITE_LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	touch $@

# uv (`pip install uv`) resolves one lock for every Python >= 3.11 and platform
# (--universal), with the same version of each package everywhere (--fork-strategy
# fewest), so a lab PC on another Python gets the versions CI tested; the site lock is
# resolved inside the full one (-c), so it pins the same versions.
lock:
	$(UV) pip compile pyproject.toml requirements-build.in --extra test --universal --fork-strategy fewest \
		--python-version 3.11 --generate-hashes -o $(LOCK)
	$(UV) pip compile pyproject.toml requirements-build.in -c $(LOCK) --universal --fork-strategy fewest \
		--python-version 3.11 --generate-hashes -o $(SITE_LOCK)

demo: $(STAMP)
	$(VENV)/bin/hapbridge demo --out $(OUT)

test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup -q

# the suite without the end-to-end runs marked slow (two processes, network namespaces,
# long scenario reproductions): for the edit-test cycle; CI runs `make test`
test-fast: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup -q -m "not slow"

bench: $(STAMP)
	$(PY) -m bench.run

clean:
	rm -rf $(VENV) out build *.egg-info
