# Set-up and the common jobs. `make demo` pre-trains on generated data; `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

# Without a GPU, take the CPU build of torch (this version is cached locally on many CI images) and
# spconv's CPU wheel. With one, keep any torch already there and take spconv for CUDA 12.x.
HAVE_GPU := $(shell command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 && echo 1)
ifeq ($(HAVE_GPU),1)
TORCH_SPEC ?= torch>=2.1,<3
SPCONV_EXTRA ?= cu124
else
TORCH_SPEC ?= torch==2.13.0
SPCONV_EXTRA ?= cpu
endif

DEMO_DATA ?= data/demo
DEMO_CFG ?= cfgs/demo/bevmae_demo.yaml
DEMO_FRAMES ?= 48

.PHONY: venv install demo test clean

$(VENV)/.installed: setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[$(SPCONV_EXTRA),test]"
	touch $@

# The real nuscenes-devkit for the info-builder tests. Its numpy<2 pin would downgrade numpy, so its
# dependencies are installed by hand and the devkit itself without them.
$(VENV)/.installed-test: $(VENV)/.installed
	$(PIP) install -q cachetools "matplotlib>=3.6" opencv-python-headless Pillow pyquaternion scikit-learn scipy
	$(PIP) install -q --no-deps "nuscenes-devkit==1.2.0"
	touch $@

venv install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(PY) tools/make_demo_data.py --out $(DEMO_DATA) --num_frames $(DEMO_FRAMES)
	$(PY) tools/train.py --cfg_file $(DEMO_CFG) --extra_tag demo

test: $(VENV)/.installed-test
	OMP_NUM_THREADS=1 $(PY) -m pytest -q tests

clean:
	rm -rf $(VENV) output build *.egg-info
