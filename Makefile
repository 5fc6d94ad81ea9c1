# Set-up and the common jobs. `make demo` pre-trains on generated data (on the GPU when torch sees one, else on the
# CPU); `make test` runs the tests.
# docs/install.md explains the switches below and lists the supported torch / CUDA / spconv combinations.
PYTHON ?= python3
VENV ?= .venv
# e.g. VENV_ARGS=--system-site-packages: the virtualenv sees the system's packages (a working GPU torch)
VENV_ARGS ?=
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

# TORCH: auto (keep a torch the virtualenv imports; else the CPU build without a GPU, PyPI's CUDA build with one),
# keep (never install torch), cpu (the CPU build: from pip's own sources when they hold it, e.g. a wheel on disk,
# else from PyTorch's CPU wheel index), cuda (PyPI's build). SPCONV_EXTRA: auto (the spconv wheel for the torch the
# virtualenv ends up with, read from its torch.version.cuda once torch is installed: the table of docs/install.md,
# in pcdet_bevmae/backends/spconv_wheels.py), or one by name: cpu, cu118, cu121, cu124, cu126.
HAVE_GPU := $(shell command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1 && echo 1)
ifeq ($(HAVE_GPU),1)
TORCH_AUTO := cuda
else
TORCH_AUTO := cpu
endif
SPCONV_EXTRA ?= auto
TORCH ?= auto
TORCH_VERSION ?= 2.13.0
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu
# The extra and wheel the recipes install: the one named, or (auto) asked of the virtualenv's torch when they run.
SPCONV_PICK = $(PY) pcdet_bevmae/backends/spconv_wheels.py
SPCONV = $(if $(filter auto,$(SPCONV_EXTRA)),$$($(SPCONV_PICK) --extra),$(SPCONV_EXTRA))
SPCONV_WHEEL = $(if $(filter auto,$(SPCONV_EXTRA)),$$($(SPCONV_PICK) --wheel),$(if $(filter cpu,$(SPCONV_EXTRA)),spconv,spconv-$(SPCONV_EXTRA)))
# The install is redone when the choice changes: this file names it.
INSTALL_CHOICE := $(VENV)/.choice-spconv-$(SPCONV_EXTRA)-torch-$(TORCH)

DEMO_DATA ?= data/demo
DEMO_CFG ?= cfgs/demo/bevmae_demo.yaml
DEMO_FRAMES ?= 48
DEMO_EPOCHS ?= 10
DEMO_OUT := output/demo/bevmae_demo/demo

PROBE_DATA ?= data/probe
PROBE_HELDOUT ?= data/probe_heldout
PROBE_RUN ?= output/probe
PROBE_FRAMES ?= 64
PROBE_PRETRAIN_EPOCHS ?= 10
PROBE_SEEDS ?= 3

# The transfer study (docs/transfer_study.md): disjoint sets of generated scenes (other seeds): unlabelled frames
# for pre-training, labelled ones (one scene each) for fine-tuning, validation ones that choose, and test ones scored
# by probe-finetune (test2, fresh for the fourth round, with the labelled frames drawn per seed; test3 for the fifth,
# FT_TEST=test3; test4 for the sixth; test, the first rounds' set). Two fine-tuning schedules: FT_STEPS (short) and FT_STEPS_LONG (converged).
FT_DATA ?= data/finetune
FT_RUN ?= output/probe_finetune
FT_PRETRAIN_FRAMES ?= 256
FT_LABELLED_FRAMES ?= 33
FT_EVAL_FRAMES ?= 16
FT_TEST_FRAMES ?= 32
FT_TEST ?= test2
FT_DRAW ?= --draw_frames
FT_PRETRAIN_EPOCHS ?= 8
FT_POINTS ?= 2,4,8,16,32
FT_SEEDS ?= 5
FT_STEPS ?= 24
FT_STEPS_LONG ?= 240
FT_LR ?= --batch_size 2 --lr 0.002
FT_THREADS ?= 1
FT_STUDY_FRAMES ?= 8
FT_TARGETS ?= normalized isotropic isotropic_no_density
FT_VARIANTS ?= voxel_masking no_token coord_norm coord_abs density ratio_0.5 ratio_0.9
FT_CKPT = $(FT_RUN)/pretrain/$(1)/ckpt/checkpoint_epoch_$(FT_PRETRAIN_EPOCHS).pth
# $(call ft_probe,EVAL_SET,STEPS)
ft_probe = OMP_NUM_THREADS=$(FT_THREADS) $(PY) tools/probe.py --data $(FT_DATA)/labelled \
	--val_data $(FT_DATA)/$(1) --finetune --seeds $(FT_SEEDS) $(FT_LR) --steps $(2)

# OpenPCDet for the bridge's tests: an installed one (`python setup.py develop`) wins; otherwise this source
# tree (Python sources only: tests/openpcdet_site stubs its compiled ops), by default the checkout next to this
# repository that docs/finetuning.md clones. In CI (CI=true) it must be there: .ci/run names CI's copy.
OPENPCDET_SRC ?= ../OpenPCDet
# Imported by OpenPCDet's data pipeline on this path and not otherwise in the test environment.
OPENPCDET_TEST_DEPS ?= scikit-image

.PHONY: venv install demo test test-core test-openpcdet probe probe-finetune probe-study probe-ablations probe-finetune-data probe-real-data probe-fair probe-fair-real probe-fair-real-long probe-fair-real-aug probe-fair-real-aug-long clean

$(INSTALL_CHOICE):
	test -x $(PY) || $(PYTHON) -m venv $(VENV_ARGS) $(VENV)
	rm -f $(VENV)/.choice-*
	touch $@

# One spconv wheel at a time (they share the `spconv` folder): a different one found is removed with the chosen
# one, which is then installed afresh.
$(VENV)/.installed: setup.py $(INSTALL_CHOICE)
	test -x $(PY) || $(PYTHON) -m venv $(VENV_ARGS) $(VENV)
	$(PIP) install -q --upgrade pip
	sh tools/scripts/install_torch.sh "$(PY)" "$(TORCH)" "$(TORCH_AUTO)" "$(TORCH_VERSION)" "$(TORCH_CPU_INDEX)"
	$(if $(filter auto,$(SPCONV_EXTRA)),$(SPCONV_PICK) --wheel,true)
	@others="$$($(PIP) list 2>/dev/null | awk '{print tolower($$1)}' | grep -E '^spconv(-cu[0-9]+)?$$' \
		| grep -vx "$(SPCONV_WHEEL)" || true)"; \
	if [ -n "$$others" ]; then echo "removing $$others $(SPCONV_WHEEL) (one spconv wheel at a time)"; \
		$(PIP) uninstall -y -q $$others $(SPCONV_WHEEL) || exit 1; fi
	$(PIP) install -q -e ".[$(SPCONV),test]"
	touch $@

# The real nuscenes-devkit for the info-builder tests. Its numpy<2 pin would downgrade numpy, so its
# dependencies are installed by hand and the devkit itself without them.
$(VENV)/.installed-test: $(VENV)/.installed
	$(PIP) install -q cachetools "matplotlib>=3.6" opencv-python-headless Pillow pyquaternion scikit-learn scipy
	$(PIP) install -q --no-deps "nuscenes-devkit==1.2.0"
	touch $@

venv install: $(VENV)/.installed

$(VENV)/.installed-viz: $(VENV)/.installed
	$(PIP) install -q -e ".[$(SPCONV),viz]"
	touch $@

demo: $(VENV)/.installed-viz
	$(PY) tools/make_demo_data.py --out $(DEMO_DATA) --num_frames $(DEMO_FRAMES)
	$(PY) tools/train.py --cfg_file $(DEMO_CFG) --extra_tag demo --epochs $(DEMO_EPOCHS) \
		--set DATA_CONFIG.DATA_PATH $(DEMO_DATA)
	$(PY) tools/make_demo_data.py --out $(DEMO_DATA)_frame --format npy --num_frames 1 --seed 7 --quiet
	$(PY) tools/visualize.py --ckpt $(DEMO_OUT)/ckpt/checkpoint_epoch_$(DEMO_EPOCHS).pth --cfg_file $(DEMO_CFG) \
		--frame $(DEMO_DATA)_frame/000000.npy --out $(DEMO_OUT)/bev.png

$(VENV)/.installed-openpcdet: $(VENV)/.installed-test
	$(PIP) install -q $(OPENPCDET_TEST_DEPS)
	touch $@

test: test-core test-openpcdet

# Without OpenPCDet, whatever the environment says about it (OPENPCDET_SRC is test-openpcdet's). TEST_WORKERS:
# pytest-xdist processes (auto: one per CPU), each test file in one of them (its module fixtures built once).
TEST_WORKERS ?= auto
test-core: $(VENV)/.installed-test
	env -u OPENPCDET_SRC OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=15 tests \
		--ignore-glob='tests/test_openpcdet_*.py'

# The tests inside OpenPCDet (tests/test_openpcdet_*.py); a skipped test fails this step.
test-openpcdet: $(VENV)/.installed-openpcdet
	@if $(PY) -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('pcdet') is None)"; then \
		echo "test-openpcdet: OpenPCDet as installed"; \
	elif [ -f "$(OPENPCDET_SRC)/pcdet/__init__.py" ]; then \
		echo "test-openpcdet: OpenPCDet from $(OPENPCDET_SRC)"; \
	elif [ "$${CI:-}" = true ]; then \
		echo "test-openpcdet: error: pcdet is not installed and there is no OpenPCDet tree at $(OPENPCDET_SRC) (set OPENPCDET_SRC)" >&2; \
		exit 1; \
	else \
		echo "test-openpcdet: skipped: pcdet is not installed and there is no OpenPCDet tree at $(OPENPCDET_SRC) (set OPENPCDET_SRC)"; \
		exit 0; \
	fi; \
	OPENPCDET_SRC="$(abspath $(OPENPCDET_SRC))" OMP_NUM_THREADS=1 $(PY) -m pytest -q -rpx --durations=10 tests/test_openpcdet_*.py

# Does the pre-training help? Labelled demo scenes (pre-training ignores the labels), a short pre-training,
# then the frozen encoder and a random-init one probed with the same center-heatmap head, frames and seeds.
# The head trains on PROBE_DATA's train split; the held-out frames are fresh scenes (another seed).
probe: $(VENV)/.installed
	$(PY) tools/make_demo_data.py --out $(PROBE_DATA) --num_frames $(PROBE_FRAMES) --quiet
	$(PY) tools/make_demo_data.py --out $(PROBE_HELDOUT) --num_frames $(PROBE_FRAMES) --seed 1 --quiet
	OMP_NUM_THREADS=1 $(PY) tools/train.py --cfg_file $(DEMO_CFG) --output_dir $(PROBE_RUN) \
		--epochs $(PROBE_PRETRAIN_EPOCHS) --ckpt_save_interval $(PROBE_PRETRAIN_EPOCHS) --workers 1 \
		--fix_random_seed --no_progress --set DATA_CONFIG.DATA_PATH $(PROBE_DATA)
	OMP_NUM_THREADS=1 $(PY) tools/probe.py --cfg_file $(DEMO_CFG) --data $(PROBE_DATA) --val_data $(PROBE_HELDOUT) \
		--compare $(PROBE_RUN)/ckpt/checkpoint_epoch_$(PROBE_PRETRAIN_EPOCHS).pth --seeds $(PROBE_SEEDS) \
		--json $(PROBE_RUN)/probe.json

# Does pre-training help a detector that fine-tunes, and with how few labels? The encoder trains with the probe's
# head (lr / 10), from the pre-training checkpoint and from random init, at FT_POINTS labelled frames x FT_SEEDS
# seeds, on both schedules; scored on the test frames only. A checkpoint already there is reused.
probe-finetune-data: $(VENV)/.installed-viz
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/pretrain --num_frames $(FT_PRETRAIN_FRAMES) \
		--frames_per_sequence 4 --seed 2 --no_annos --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/labelled --num_frames $(FT_LABELLED_FRAMES) \
		--frames_per_sequence 1 --seed 0 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/validation --num_frames $(FT_EVAL_FRAMES) \
		--frames_per_sequence 1 --seed 4 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/test --num_frames $(FT_EVAL_FRAMES) \
		--frames_per_sequence 1 --seed 5 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/test2 --num_frames $(FT_TEST_FRAMES) \
		--frames_per_sequence 1 --seed 6 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/test3 --num_frames $(FT_TEST_FRAMES) \
		--frames_per_sequence 1 --seed 7 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/test4 --num_frames $(FT_TEST_FRAMES) \
		--frames_per_sequence 1 --seed 8 --quiet
	$(PY) tools/make_demo_data.py --out $(FT_DATA)/test5 --num_frames $(FT_TEST_FRAMES) \
		--frames_per_sequence 1 --seed 9 --quiet

# The transfer study's seventh round (docs/transfer_study.md): each init at its best encoder lr, chosen on the
# validation frames, box AP on one fresh test set; on generated scenes (probe-fair) and on real nuScenes scans
# (probe-fair-real: REAL_NUSCENES is a folder holding scene-0916 of nuScenes v1.0-mini, samples/ and v1.0-mini/).
REAL_NUSCENES ?= ../shared/data/nuscenes-mini-scene-0916
REAL_RUN ?= output/real
REAL_CFG ?= cfgs/real/bevmae_nuscenes_cpu.yaml
REAL_EPOCHS ?= 72
FAIR_RUN ?= output/fair

probe-real-data: $(VENV)/.installed-test
	PYTHON=$(PY) bash tools/scripts/make_real_nuscenes.sh $(REAL_NUSCENES) data

probe-fair: probe-finetune-data
	$(call ft_pretrain,full,$(DEMO_CFG))
	PYTHON=$(PY) CKPT=$(call FT_CKPT,full) bash tools/scripts/fair_comparison.sh $(FAIR_RUN)/generated

REAL_CKPT = $(REAL_RUN)/pretrain/ckpt/checkpoint_epoch_$(REAL_EPOCHS).pth
REAL_FAIR = PYTHON=$(PY) CFG=$(REAL_CFG) CKPT=$(REAL_CKPT) LABELLED=data/real0916_test/labelled \
	VALIDATION=data/real0916_val/validation TEST=data/real0916_test/test EXTRA="--classes car"

$(REAL_CKPT):
	OMP_NUM_THREADS=1 $(PY) tools/train.py --cfg_file $(REAL_CFG) --output_dir $(REAL_RUN)/pretrain \
		--epochs $(REAL_EPOCHS) --ckpt_save_interval 24 --workers 1 --fix_random_seed --no_progress

probe-fair-real: probe-real-data $(REAL_CKPT)
	$(REAL_FAIR) TEST_POINTS=8 bash tools/scripts/fair_comparison.sh $(FAIR_RUN)/real

# The eighth round: real scans only, all 14 labelled frames, 480 steps, both inits at their own rate.
probe-fair-real-long: probe-real-data $(REAL_CKPT)
	$(REAL_FAIR) STEPS=480 GRID=6.7e-4,2e-3 VAL_POINTS=14 VAL_SEEDS=1 TEST_POINTS=14 TEST_SEEDS=5 EVAL_EVERY=96 \
		LONGER=0 MIN_BOX_MAP=0.05 bash tools/scripts/fair_comparison.sh $(FAIR_RUN)/real_long

# The ninth round: the eighth's, with the grid symmetries as augmentation (--augment) and 320 steps.
probe-fair-real-aug: probe-real-data $(REAL_CKPT)
	$(REAL_FAIR) STEPS=320 GRID=6.7e-4,2e-3 VAL_POINTS=14 VAL_SEEDS=1 TEST_POINTS=14 TEST_SEEDS=5 EVAL_EVERY=80 \
		LONGER=0 MIN_BOX_MAP=0.05 EXTRA="--classes car --augment" bash tools/scripts/fair_comparison.sh \
		$(FAIR_RUN)/real_aug

# The tenth round: the ninth's with 640 steps, each init at the rate the ninth's validation chose.
probe-fair-real-aug-long: probe-real-data $(REAL_CKPT)
	$(REAL_FAIR) STEPS=640 RATES=pretrained=0.002,random=0.00067 VAL_POINTS=14 VAL_SEEDS=1 TEST_POINTS=14 \
		TEST_SEEDS=5 EVAL_EVERY=80 LONGER=0 MIN_BOX_MAP=0.05 EXTRA="--classes car --augment" \
		bash tools/scripts/fair_comparison.sh $(FAIR_RUN)/real_aug_long

# $(call ft_pretrain,NAME,CFG): pre-train one variant on the unlabelled frames unless its checkpoint exists.
ft_pretrain = test -f $(call FT_CKPT,$(1)) || OMP_NUM_THREADS=$(FT_THREADS) $(PY) tools/train.py --cfg_file $(2) \
	--output_dir $(FT_RUN)/pretrain/$(1) --epochs $(FT_PRETRAIN_EPOCHS) --ckpt_save_interval 1 \
	--workers 1 --fix_random_seed --no_progress --set DATA_CONFIG.DATA_PATH $(FT_DATA)/pretrain

probe-finetune: probe-finetune-data
	$(call ft_pretrain,full,$(DEMO_CFG))
	for steps in $(FT_STEPS) $(FT_STEPS_LONG); do $(call ft_probe,$(FT_TEST),$$steps) --cfg_file $(DEMO_CFG) \
		$(FT_DRAW) --compare $(call FT_CKPT,full) --train_frames $(FT_POINTS) --json $(FT_RUN)/sweep_$${steps}.json \
		--plot $(FT_RUN)/sweep_$${steps}.png || exit 1; done

# The choice of the default target: each candidate of cfgs/demo/targets/ pre-trained like `full`, all fine-tuned at
# FT_STUDY_FRAMES labelled frames against random init on the validation frames, on both schedules.
probe-study: probe-finetune-data
	for v in $(FT_TARGETS); do $(call ft_pretrain,$$v,cfgs/demo/targets/$$v.yaml) || exit 1; done
	for steps in $(FT_STEPS) $(FT_STEPS_LONG); do $(call ft_probe,validation,$$steps) --cfg_file $(DEMO_CFG) \
		--random --train_frames $(FT_STUDY_FRAMES) --json $(FT_RUN)/study_$${steps}.json \
		$(foreach v,$(FT_TARGETS),--variant $(v) cfgs/demo/targets/$(v).yaml $(call FT_CKPT,$(v))) || exit 1; done

# The paper's ablations in small: `full` is the default demo config (DEMO_CFG), each variant of
# cfgs/demo/ablations/ the default with one switch changed, all pre-trained alike and fine-tuned at
# FT_STUDY_FRAMES labelled frames against random init on the validation frames.
probe-ablations: probe-finetune-data
	for v in $(FT_VARIANTS); do $(call ft_pretrain,$$v,cfgs/demo/ablations/$$v.yaml) || exit 1; done
	$(call ft_pretrain,full,$(DEMO_CFG))
	$(call ft_probe,validation,$(FT_STEPS)) --cfg_file $(DEMO_CFG) --random --train_frames $(FT_STUDY_FRAMES) \
		--json $(FT_RUN)/ablations.json --variant full $(DEMO_CFG) $(call FT_CKPT,full) \
		$(foreach v,$(FT_VARIANTS),--variant $(v) cfgs/demo/ablations/$(v).yaml $(call FT_CKPT,$(v)))

clean:
	rm -rf $(VENV) output build *.egg-info
