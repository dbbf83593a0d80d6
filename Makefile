# d3nav — set-up and main targets.  `make help` lists them.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.install-stamp
CONFIG ?= pipelines/configs/default.yaml
ARGS ?=
BENCH ?=
TORCH_PINS := torch==2.14.1 torchvision==0.29.1

.PHONY: help install lock system-deps test test-slow dataset publish report train-gpt eval-gpt drive segmenter segmenter-synthetic world-model scaling-curve paper-tables bench bench-quick bench-status lint format clean distclean

help:
	@echo "make install      create $(VENV) from scratch (quick when nothing changed)"
	@echo "make lock         rewrite constraints.txt from $(VENV) (the versions the bench records use)"
	@echo "make dataset      build the dataset (CONFIG=$(CONFIG), extra flags in ARGS=...)"
	@echo "make test         run the tests"
	@echo "make publish      publish the dataset (TO=hf://datasets/OWNER/NAME or a folder)"
	@echo "make report       HTML report of the build + screenshot"
	@echo "make train-gpt    train the world model, sized to the device (plan printed first) -> work/gpt"
	@echo "make drive        the driving agent on RECORDING=spec with GPT_CKPT -> work/drive"
	@echo "make segmenter    the segmenter the build uses, trained on CamVid (CAMVID=$(CAMVID)) + the synthetic world -> work/models/segmenter.pt"
	@echo "make segmenter-synthetic  the synthetic-only segmenter (no CamVid needed) -> work/models/segmenter-synthetic.pt"
	@echo "make world-model  the 10,000-frame world-model dataset + the GPT trained on it -> work/world-model"
	@echo "make scaling-curve the world model trained on 1/8 .. all of its drives, scored on test -> work/world-model/scaling"
	@echo "make paper-tables the paper's Tables 1-3 measured on it -> work/paper-tables/paper_tables.md"
	@echo "make test-slow    run the slower tests too"
	@echo "make bench        run the benchmarks (BENCH=name for a subset) -> tests/bench/RESULTS.md"
	@echo "make bench-quick  the benchmarks with reduced budgets (smoke runs -> tests/bench/_scratch)"
	@echo "make bench-status which stored benchmark groups are stale or missing, and how to refresh them"
	@echo "make lint         ruff"
	@echo "make clean        remove build outputs (keeps $(VENV)); distclean removes it too"

install: system-deps $(STAMP)

# Debian packages: libusb-1.0-0 for open3d; chromium (headless) for the report's
# screenshot test. Each is installed only when missing.
system-deps:
	@SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
	  $$SUDO apt-get install -y libusb-1.0-0 || { $$SUDO apt-get update && $$SUDO apt-get install -y libusb-1.0-0; }; \
	fi; \
	if ! command -v chromium >/dev/null 2>&1; then \
	  echo "installing Debian package chromium (report screenshots)"; \
	  $$SUDO apt-get install -y chromium || { $$SUDO apt-get update && $$SUDO apt-get install -y chromium; } || \
	    echo "warning: chromium not installed; the report screenshot test will skip"; \
	fi

# constraints.txt: the exact versions the bench records were measured with (see its header)
$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt $(TORCH_PINS)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	@touch $@

# rewrite constraints.txt from what $(VENV) holds now (after an upgrade; then rerun the bench)
lock: install
	@{ sed -n '/^#/p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v '^d3nav' | \
	  sed 's/$$/ ; python_version == "3.11" and platform_machine == "x86_64" and sys_platform == "linux"/'; } > constraints.txt.new
	@mv constraints.txt.new constraints.txt
	@echo "wrote constraints.txt; rerun the benchmarks (make bench) so the records match it"

test: install
	$(PY) -m pytest -q

test-slow: install
	$(PY) -m pytest -q -m "slow or not slow"

dataset: install
	$(VENV)/bin/d3nav build --config $(CONFIG) $(ARGS)

# make publish TO=hf://datasets/OWNER/NAME (token in $$HF_TOKEN) or TO=/some/folder
DATASET ?= work/dataset
publish: install
	$(VENV)/bin/d3nav publish $(DATASET) --to $(TO) $(ARGS)

# the segmenter the build uses when present: CamVid's real train frames + the synthetic world,
# held out on CamVid val (CPU budget: see autolabel/segmentation/train.py). CamVid (SegNet layout)
# is not redistributable, so it is not fetched: point CAMVID at your copy.
CAMVID ?= ../shared/data/camvid
# torch threads of the training (the measured recipe used 2, this machine's cores, and nothing else running)
SEG_THREADS ?= 2
segmenter: install
	@test -d "$(CAMVID)/train" || { echo "make segmenter: no CamVid at '$(CAMVID)' (expected train/, trainannot/, val/, valannot/ in SegNet's layout); set CAMVID=DIR, or run 'make segmenter-synthetic' for the synthetic-only model" >&2; exit 2; }
	nice -n 10 $(VENV)/bin/d3nav train-segmenter --camvid $(CAMVID) --threads $(SEG_THREADS) --out work/models/segmenter.pt $(ARGS)

# the synthetic-only segmenter (the build's fall-back when work/models/segmenter.pt is absent)
segmenter-synthetic: install
	nice -n 10 $(VENV)/bin/d3nav train-segmenter --threads $(SEG_THREADS) --out work/models/segmenter-synthetic.pt $(ARGS)

# the world model on the built dataset (GPU used when present)
train-gpt: install
	$(VENV)/bin/d3nav train-gpt --data $(DATASET) --out work/gpt $(ARGS)

# the world-model dataset (50 drives, 10,000 frames, causes in the rows) and the GPT trained on it,
# the CPU recipe within an hour (a GPU is used when present)
WM_DATA ?= work/world-model/dataset
world-model: install
	$(VENV)/bin/d3nav build --config pipelines/configs/world-model.yaml $(ARGS)
	$(VENV)/bin/d3nav train-gpt --data $(WM_DATA) --out work/world-model/gpt --max-time 3600

# the data-scaling curve on it: the CPU recipe on 1/8, 1/4, 1/2 and all 40 training drives, the same
# budget per frame (1/8 + 1/4 + 1/2 + 1 of an hour: about 2 h on a 2-core CPU) -> work/world-model/scaling
scaling-curve: install
	$(VENV)/bin/d3nav scaling-curve --data $(WM_DATA) --out work/world-model/scaling --full-budget 3600 $(ARGS)

# the paper's Tables 1-3 for the world-model dataset and GPT (add ARGS="--tokenizer CKPT --frames DIR..." for Table 2)
paper-tables: install
	$(VENV)/bin/d3nav paper-tables --data $(WM_DATA) --gpt work/world-model/gpt --out work/paper-tables $(ARGS)

# the world model's metrics on the dataset's test split (GPT_CKPT=..., extra flags e.g. ARGS="--figure fig4.png")
GPT_CKPT ?= work/gpt/finetune/best.pt
eval-gpt: install
	$(VENV)/bin/d3nav eval-gpt --ckpt $(GPT_CKPT) --data $(DATASET) --out work/gpt-eval.json $(ARGS)

# the driving agent on one recording (RECORDING=spec; GPT_CKPT as above): controls.csv + drive.mp4 in work/drive
RECORDING ?= synthetic:seed=9,frames=200
drive: install
	$(VENV)/bin/d3nav drive "$(RECORDING)" --gpt $(GPT_CKPT) --data $(DATASET) --out work/drive $(ARGS)

report: install
	$(VENV)/bin/d3nav report $(DATASET) --screenshot work/report.png

bench: install
	$(PY) -m tests.bench.run $(if $(BENCH),--only $(BENCH))

bench-quick: install
	$(PY) -m tests.bench.run --quick --out tests/bench/_scratch $(if $(BENCH),--only $(BENCH))

bench-status: install
	$(PY) -m tests.bench.status $(ARGS)

lint: install
	$(VENV)/bin/ruff check autolabel models pipelines tests

format: install
	$(VENV)/bin/ruff format autolabel models pipelines tests

clean:
	rm -rf work build tests/bench/_scratch .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -not -path './$(VENV)/*' -exec rm -rf {} +

distclean: clean
	rm -rf $(VENV) *.egg-info
