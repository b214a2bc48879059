# The two commands of the README: `make demo` and `make test`. Everything else is a helper.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-$(shell cat setup.cfg pyproject.toml | cksum | cut -d' ' -f1)
DEMO   ?= results/demo
# -n: pytest-xdist workers (CI has 2 cores)
JOBS   ?= 2

.PHONY: demo test docs bench results clean

$(STAMP):
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first: the CPU 2.13.0 build on disk; a bare `torch` requirement would pull a CUDA build
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[render,dev]'
	# pyrender pins PyOpenGL 3.1.0; the OSMesa fallback needs >= 3.1.5 (EGL works with both)
	$(PY) -m pip install -q --no-deps 'PyOpenGL==3.1.9'
	rm -f $(VENV)/.installed-*; touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/torchgesture demo --out $(DEMO)

# pytest's exit code 5 ("no tests collected") is a failure here: a suite that runs nothing is broken.
test: $(STAMP)
	$(PY) -m pytest -n $(JOBS) -q
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir build/site

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir build/site

# the speed benchmarks of docs/benchmarks.md (peers installed by the bench extra)
bench: $(STAMP)
	$(PY) -m pip install -q -e '.[bench]'
	for b in dtak em search_hour render; do $(PY) benchmarks/$$b.py || exit 1; done

# regenerate docs/results.md and its figures (long: every results script in turn)
results: $(STAMP)
	$(PY) -m pip install -q -e '.[bench]'
	$(PY) benchmarks/results.py

clean:
	rm -rf $(VENV) build results .pytest_cache
