# Two commands do all the set-up on a fresh machine with Python 3.11:
#   make demo   venv + install + ingest the bundled real Karlsruhe sample + print poses + serve on 127.0.0.1:8000
#   make test   venv + install + the test suite (all but the tests marked slow; make test-slow runs those)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
DB     ?= demo/mri3d.sqlite
PORT   ?= 8000

.PHONY: demo demo-data test test-slow bench clean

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
	@echo "mri3d: the measuring page is at http://127.0.0.1:$(PORT)/ (open /?pair=1 for a pair)"
	$(BIN)/mri3d serve --db $(DB) --host 127.0.0.1 --port $(PORT)

test: $(BIN)/mri3d
	$(BIN)/python -m pytest -q -m "not slow"

# the long end-to-end checks (SIGKILL crash safety, terrain --follow as a process): CI runs them too
test-slow: $(BIN)/mri3d
	$(BIN)/python -m pytest -q -m slow

# make bench: every benchmark, each writing its JSON to bench/results/ (overwritten, never merged). It runs
# from a fresh clone: a section that needs ../shared/data or pycolmap says so and is skipped; a script that
# fails does not stop the others, and the target fails at the end naming it. Options per script, e.g.
#   make bench RELOCALIZE_ARGS="--sizes 10,100,1000" INGEST_ARGS="--pairs 20 --repeat 1"
BENCH_SCRIPTS ?= cli_startup ingest blas_threads measure load ecosystem terrain condense relocalize retrieval_index retrieval_scale relocalize_eval relocalize_far calibrate_matcher tie_points adjust adjust_karlsruhe

bench: $(BIN)/mri3d
	@echo "bench: installing the bench extra (pycolmap)"
	@$(BIN)/python -m pip install --quiet -e '.[test,bench]' || \
	  echo "bench: could not install the bench extra (pycolmap): the COLMAP comparison will be skipped"
	@failed=""; for s in $(BENCH_SCRIPTS); do \
	  if [ ! -f bench/$$s.py ]; then echo "bench: bench/$$s.py is not in this checkout: skipped"; continue; fi; \
	  case $$s in \
	    ingest) args="$(INGEST_ARGS)";; measure) args="$(MEASURE_ARGS)";; terrain) args="$(TERRAIN_ARGS)";; \
	    relocalize) args="$(RELOCALIZE_ARGS)";; relocalize_eval) args="$(RELOCALIZE_EVAL_ARGS)";; \
	    relocalize_far) args="$(RELOCALIZE_FAR_ARGS)";; calibrate_matcher) args="$(CALIBRATE_MATCHER_ARGS)";; \
	    tie_points) args="$(TIE_POINTS_ARGS)";; adjust) args="$(ADJUST_ARGS)";; load) args="$(LOAD_ARGS)";; \
	    condense) args="$(CONDENSE_ARGS)";; \
	    *) args="";; \
	  esac; \
	  echo "== bench/$$s.py $$args"; \
	  nice $(BIN)/python bench/$$s.py $$args || { echo "bench: bench/$$s.py FAILED"; failed="$$failed $$s"; }; \
	done; \
	if [ -n "$$failed" ]; then echo "bench: failed:$$failed (the other results are in bench/results/)"; exit 1; fi; \
	echo "bench: done; results in bench/results/"

clean:
	rm -rf demo $(VENV) .pytest_cache .hypothesis
