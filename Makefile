# crowdpath: `make run` sets up and serves on 127.0.0.1:8000; `make test` sets up and tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: install docs-install system-packages typescript-client warm-up run test test-lowest docs bench experiments figures openapi constraints clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The documentation's packages (pyproject.toml's `docs` extra), on top of the venv above.
DOCS_STAMP := $(VENV)/.installed-docs
$(DOCS_STAMP): $(STAMP)
	$(BIN)/pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[test,docs]'
	touch $@

docs-install: $(DOCS_STAMP)

# Compiles the kernels first (warm-up, below), so that the first plans are not held while
# the server compiles them (tens of seconds on a fresh checkout, a second after).
run: install warm-up
	$(BIN)/crowdpath serve --demo --host $(HOST) --port $(PORT)

# The tests start a throwaway PostgreSQL server, HAProxy and Chromium themselves.
system-packages:
	.ci/system-packages

# Compiles core's numba kernels into their cache first (tens of seconds on a fresh checkout,
# a second after): otherwise the server would compile them after it starts (/readyz 503
# and plans held meanwhile), and the tests' in-process apps while they run.
warm-up: install
	$(BIN)/python -c "import core; print(f'crowdpath: compiled kernels ready in {core.warm_up():.1f} s, cached: {core.kernel_cache().describe()}')"

# The TypeScript client's packages (npm ci in clients/typescript, from the npm registry),
# for tests/service/test_typescript_client.py; again only when its package-lock.json changes.
typescript-client: system-packages
	clients/typescript/install

test: install system-packages typescript-client warm-up
	$(BIN)/python -m pytest -n 2 --dist loadfile -q

# The same tests on the lowest versions pyproject.toml's bounds allow (uv's lowest-direct:
# every declared dependency at its lower bound, the rest as they resolve), in a venv of their
# own; its kernels get a cache of their own too (numba's cache is per numba version).
LOWEST ?= .venv-lowest
LOWEST_ENV := NUMBA_CACHE_DIR=$(abspath $(LOWEST))/numba-cache

$(LOWEST)/.installed: pyproject.toml
	rm -rf $(LOWEST)
	$(PYTHON) -m venv $(LOWEST)
	$(LOWEST)/bin/pip install --quiet --disable-pip-version-check uv
	$(LOWEST)/bin/uv pip install --quiet --python $(LOWEST)/bin/python \
		--resolution lowest-direct -e '.[test]'
	touch $@

test-lowest: $(LOWEST)/.installed system-packages typescript-client
	$(LOWEST_ENV) $(LOWEST)/bin/python -c "from core import warm_up; warm_up()"
	$(LOWEST_ENV) $(LOWEST)/bin/python -m pytest -n 2 --dist loadfile -q

# The documentation site from docs/ and mkdocs.yml into site/; --strict: a broken link fails.
docs: docs-install
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: install
	$(BIN)/python bench/core_bench.py

experiments: install
	$(BIN)/crowdpath experiments

figures: install
	$(BIN)/crowdpath figures --out docs

openapi: install
	$(BIN)/crowdpath openapi

# Pin what pyproject.toml resolves to today (run after changing dependencies).
constraints: install docs-install
	{ sed -n '1,3p' constraints.txt; $(BIN)/pip freeze --exclude-editable | grep -v '^crowdpath'; } > constraints.new
	mv constraints.new constraints.txt

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build site *.egg-info
