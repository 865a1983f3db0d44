# The two commands a new user needs: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
TORCH_VERSION ?= 2.13.0

.PHONY: demo report test install proto bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first, pinned, so that the range in pyproject.toml is already satisfied
	# (a bare `torch` would pull a multi-GB CUDA build).
	$(PY) -m pip install -q "torch==$(TORCH_VERSION)"
	$(PY) -m pip install -q -e ".[test]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/pipelines demo --out demo_out

# The demo chain's HTML page again (pipelines report), e.g. after another evaluation.
report: install
	$(VENV)/bin/pipelines report --artifacts demo_out/artifacts --out demo_out/report

test: install
	$(PY) -m pytest -q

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
