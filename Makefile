# Set-up is two commands: `make demo` (the main job; CPU when there is no GPU) and `make test`.
# Both create .venv on first use. torch is pinned to 2.13.0 and chosen by pip: on our machines
# that wheel lies on local disk as a CPU build; a bare `torch` requirement could pull a multi-GB
# CUDA build. Override with `make TORCH_SPEC='torch>=2.6' test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench clean scenes

# pip byte-compiles every file it installs (torch alone has thousands), which was most of the set-up
# time: --no-compile skips that, and Python writes the .pyc of what is imported on first use (so
# PYTHONDONTWRITEBYTECODE, set in some containers, is not passed on to the commands below).
unexport PYTHONDONTWRITEBYTECODE

# The packages are installed by uv (a pip in Rust): pip spent about 60 s of CPU resolving this project's
# 70 packages and 21 s unpacking torch alone; uv installs them all, torch included, in about 20 s (the same
# versions; docs/benchmarks.md, "Set-up"). pip still chooses torch: `pip download` of $(TORCH_SPEC) takes
# the wheel pip would install (here the local CPU build), and uv installs that file. The venv is made
# without pip (ensurepip took ~10 s); pip installs uv into it and uv adds pip. --no-cache: nothing is left
# in ~/.cache (uv's cache of these wheels is 1.4 GB). Where any of that fails (an index without uv, a pip
# without --python), pip does the whole install in a venv of its own, as before.
$(STAMP): pyproject.toml
	rm -rf $(VENV)/wheels
	( $(PYTHON) -m venv --without-pip $(VENV) \
	  && $(PYTHON) -m pip download -q --no-deps -d $(VENV)/wheels "$(TORCH_SPEC)" \
	  && $(PYTHON) -m pip --python $(PY) install -q --no-compile "uv>=0.5" \
	  && $(VENV)/bin/uv pip install -q --no-cache --python $(PY) $(VENV)/wheels/*.whl -e ".[dev]" pip ) \
	  || ( $(PYTHON) -m venv --clear $(VENV) && $(PY) -m pip install -q --no-compile "$(TORCH_SPEC)" \
	       && $(PY) -m pip install -q --no-compile -e ".[dev]" )
	rm -rf $(VENV)/wheels
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/aslam demo --out results/demo

# Tests run in $(JOBS) pytest-xdist workers, one test file per worker at a time (--dist loadfile: a file's
# module-scoped simulators are built once); Warp's kernel cache is safe to share between them. JOBS=0: serial.
JOBS ?= 2
XDIST := $(if $(filter 0,$(JOBS)),,-n $(JOBS) --dist loadfile)

test: $(STAMP)
	$(PY) -m pytest -q $(XDIST) --durations=15 tests

# the inner loop: everything but the tests marked slow (pyproject.toml [tool.pytest.ini_options] markers)
test-fast: $(STAMP)
	$(PY) -m pytest -q $(XDIST) -m "not slow" tests

lint: $(STAMP)
	$(VENV)/bin/ruff check aslam tools tests
	$(VENV)/bin/ruff format --check aslam tools tests

bench: $(STAMP)
	$(VENV)/bin/aslam bench --what sim

scenes: $(STAMP)
	$(PY) tools/maze2mjcf.py assets/layouts/paper_mazes.json --out-dir assets/mjcf

clean:
	rm -rf $(VENV) results
