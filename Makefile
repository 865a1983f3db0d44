# The two commands a new user needs: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The lock: the exact version of every package of the venv (constraints.txt says how it
# was made); the byte-pinned chain test requires its versions (EV_REQUIRE_PINNED below).
LOCK := constraints.txt
TORCH_VERSION := $(shell sed -n 's/^torch==//p' $(LOCK))

.PHONY: demo report test install proto bench clean

$(VENV)/.installed: pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c $(LOCK) --upgrade pip
	# torch first, pinned, so that the range in pyproject.toml is already satisfied
	# (a bare `torch` would pull a multi-GB CUDA build).
	$(PY) -m pip install -q -c $(LOCK) "torch==$(TORCH_VERSION)"
	$(PY) -m pip install -q -c $(LOCK) -e ".[test]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/pipelines demo --out demo_out

# The demo chain's HTML page again (pipelines report), e.g. after another evaluation.
report: install
	$(VENV)/bin/pipelines report --artifacts demo_out/artifacts --out demo_out/report

# EV_REQUIRE_PINNED=1: tests/test_pinned_chain.py fails (instead of skipping) where the
# byte-writing libraries are not the versions its pin was made with.
test: install
	EV_REQUIRE_PINNED=1 $(PY) -m pytest -q

bench: install
	$(PY) benchmarks/bench_read_decode.py
	$(PY) benchmarks/bench_stages.py
	$(PY) benchmarks/bench_latent.py
	$(PY) benchmarks/bench_models.py
	$(PY) benchmarks/bench_transformer.py

# Regenerate the committed protobuf modules from womd_curation/proto/*.proto (the Scenario
# schema and the motion challenge submission).
# grpcio-tools 1.64 emits gencode for protobuf 5.26, which every runtime >= 5.26.1 accepts.
proto:
	$(PYTHON) -m venv /tmp/ev-protoc && /tmp/ev-protoc/bin/pip install -q "grpcio-tools==1.64.1"
	/tmp/ev-protoc/bin/python -m grpc_tools.protoc -I. --python_out=. womd_curation/proto/scenario.proto womd_curation/proto/motion_submission.proto

clean:
	rm -rf $(VENV) demo_out artifacts
