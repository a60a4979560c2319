# Two commands do all the set-up on a fresh machine with Python 3.11:
#   make demo   venv + install + ingest the bundled real Karlsruhe sample + print poses + serve on 127.0.0.1:8000
#   make test   venv + install + the whole test suite
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
DB     ?= demo/mri3d.sqlite
PORT   ?= 8000

.PHONY: demo demo-data test bench clean

$(BIN)/mri3d: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

demo-data: $(BIN)/mri3d
	$(BIN)/mri3d ingest manifest fixtures/karlsruhe/manifest.json --db $(DB)
	$(BIN)/mri3d pairs --db $(DB) --limit 5
	$(BIN)/mri3d pairs --db $(DB) --near 49.0113716,8.3642036 --radius-m 5
	$(BIN)/mri3d pair 1 --db $(DB)
	$(BIN)/mri3d map --db $(DB) --out $(dir $(DB))track.png

demo: demo-data
	$(BIN)/mri3d serve --db $(DB) --host 127.0.0.1 --port $(PORT)

test: $(BIN)/mri3d
	$(BIN)/python -m pytest -q

bench: $(BIN)/mri3d
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python bench/ingest.py
	$(BIN)/python bench/measure.py
	$(BIN)/python bench/terrain.py
	$(BIN)/python bench/relocalize.py
	$(BIN)/python bench/relocalize_eval.py

clean:
	rm -rf demo $(VENV) .pytest_cache .hypothesis
