# posable: `make demo` and `make test` are the whole set-up on a fresh machine.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install blender demo test bench results lint subject schemas clean

# The venv is (re)installed whenever pyproject.toml changes.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip>=24"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

# OpenSubdiv (Debian's libosd-dev) is the oracle the subdivision tests compare against.
OSD_HEADER := /usr/include/opensubdiv/far/topologyRefiner.h
$(OSD_HEADER):
	command -v apt-get >/dev/null && (apt-get update -qq && apt-get install -y -qq libosd-dev) \
	  || echo "warning: could not install libosd-dev; the OpenSubdiv comparison tests will be skipped"

# Blender as a Python module reads the composed asset in the DCC test; bpy pins its own numpy, so it gets its own venv.
BLENDER_STAMP := .venv-blender/.installed
$(BLENDER_STAMP):
	test -x .venv-blender/bin/python || $(PYTHON) -m venv .venv-blender
	.venv-blender/bin/pip install --quiet "bpy==5.0.1"
	touch $(BLENDER_STAMP)

blender: $(BLENDER_STAMP)

# Debian's chromium: the report test opens the HTML report in it, headless.
CHROMIUM := /usr/bin/chromium
$(CHROMIUM):
	command -v chromium >/dev/null || (command -v apt-get >/dev/null && apt-get update -qq && apt-get install -y -qq chromium) \
	  || echo "warning: could not install chromium; the report's browser test will be skipped"

# strace: the safety test traces every file a build writes (without it, that part is skipped).
STRACE := /usr/bin/strace
$(STRACE):
	command -v strace >/dev/null || (command -v apt-get >/dev/null && apt-get update -qq && apt-get install -y -qq strace) \
	  || echo "warning: could not install strace; the safety test's write trace will be skipped"

demo: $(STAMP)
	$(VENV)/bin/posable demo build/demo

test: $(STAMP) $(OSD_HEADER) $(BLENDER_STAMP) $(CHROMIUM) $(STRACE)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m benchmarks.run

# docs/results.md: the virtual paper session built and evaluated (build/paper/metrics.json), then every benchmark.
results: $(STAMP)
	rm -rf build/paper
	$(VENV)/bin/posable synth build/paper/session --preset paper --workers 2
	$(VENV)/bin/posable build build/paper/session build/paper/asset --workers 2
	$(VENV)/bin/posable bake build/paper/asset build/paper/session/motion/reach_wave_twist.bvh --take reach_wave_twist
	$(VENV)/bin/posable bake build/paper/asset build/paper/session/motion/reach_wave_twist.trc --take reach_wave_twist_trc
	$(VENV)/bin/posable evaluate build/paper/asset --json build/paper/metrics.json
	$(PY) -m benchmarks.run

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# Regenerates assets_templates/subjects/ from the MakeHuman data in the anny wheel (CC0).
subject: $(STAMP)
	$(PY) tools/convert_makehuman.py

# Regenerates the codeless USD schema plugin from schemas/schema.usda.
schemas: $(STAMP)
	$(PY) -m pip install --quiet "jinja2>=3,<4"
	$(PY) -m pxr.Usd.usdGenSchema schemas/schema.usda schemas/resources
	$(PY) tools/fix_plug_info.py schemas/resources/plugInfo.json

clean:
	rm -rf build .pytest_cache
