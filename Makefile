# Two commands do all set-up on a fresh clone: `make demo` and `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEMO_OUT ?= demo-out

.PHONY: demo test install bench clean proto

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel

# Reinstall (and so regenerate roadtrace/v1 and roadtrace/kserve, see setup.py) whenever the
# build inputs change: the project, its build hook, the proto generator or any .proto.
PROTOS  := $(wildcard proto/*/*.proto proto/*/*/*.proto)

$(STAMP): pyproject.toml setup.py proto/build.py $(PROTOS) | $(BIN)/python
	$(BIN)/pip install -q -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	OMP_NUM_THREADS=2 $(BIN)/python -m pytest tests

demo: $(STAMP)
	$(BIN)/roadtrace demo --out $(DEMO_OUT)

bench: $(STAMP)
	$(BIN)/python -m bench

proto: $(STAMP)
	$(BIN)/python proto/build.py .

clean:
	rm -rf $(VENV) $(DEMO_OUT) build *.egg-info
