# `make run` and `make test` do all the set-up on a fresh machine (the .installed stamp) first.
PYTHON ?= python3
PLUGINS := plugins/fusionkit-complementary plugins/fusionkit-peers

# the C core is built by the install (CMakeLists.txt): a changed C file re-runs it
.installed: pyproject.toml CMakeLists.txt $(wildcard core/*/*) $(wildcard plugins/*/pyproject.toml)
	@# ecospy (an independent FMU importer used by the tests) needs Debian's libtbb12
	@if ! ldconfig -p | grep -q 'libtbb.so.12'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    (apt-get update -qq && apt-get install -y -qq libtbb12) >/dev/null; \
	  else echo "note: libtbb12 is missing; the ecospy FMU test will be skipped"; fi; \
	fi
	$(PYTHON) -m pip install -q -e ".[test]"
	for p in $(PLUGINS); do if [ -d $$p ]; then $(PYTHON) -m pip install -q -e $$p || exit 1; fi; done
	touch .installed

install: .installed

run: .installed
	$(PYTHON) -m fusionkit run configs/paper_test1.yaml -o runs/paper_test1.mcap --eval --eval-out runs/paper_test1

# the whole suite on every core (pytest-xdist; the test extra): one worker per core, each test file on one
# worker so that a module's fixtures (FMU builds, reference runs, the sdist and wheel) are built once
test: .installed
	$(PYTHON) -m pytest -q -n auto --dist loadfile

# the inner loop: everything not marked slow (under a minute on an idle machine)
test-fast: .installed
	$(PYTHON) -m pytest -q -m "not slow"

# what CI checks besides the tests: ruff's lint rules and format, and mypy (all configured in pyproject.toml);
# `$(PYTHON) -m ruff format .` rewrites a tree the format check refuses
lint: .installed
	$(PYTHON) -m ruff check .
	$(PYTHON) -m ruff format --check .
	$(PYTHON) -m mypy

# the JSON Schema the configs' modeline names, for the plugins of this repository
schema: .installed
	$(PYTHON) -m fusionkit schema --only fusionkit --only fusionkit-peers --only fusionkit-complementary \
	  -o configs/fusionkit.schema.json

.PHONY: install run test test-fast lint schema
