# make setup: .venv with everything, from nothing (pip finds torch 2.14.1 and torchvision 0.29.1 in its configured wheel folder or index).
# make test:  setup + the whole test suite.   make demo: setup + the main job on the built-in model.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export OMP_NUM_THREADS ?= 2

.PHONY: setup test demo clean

setup: $(STAMP)

$(STAMP): requirements.lock pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -c "import torch, torchvision, open_clip, librosa, transformers, bpy; print('setup ok: torch', torch.__version__)"
	touch $(STAMP)

test: setup
	$(PY) -m pytest tests

demo: setup
	$(PY) -m ude_research.demo

clean:
	rm -rf .venv
