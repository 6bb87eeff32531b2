# Two commands: `make demo` (the main job on the embedded synthetic world) and `make test`.
# Both create .venv when missing and install what they need. torch is pinned to the CPU wheel here; on a
# GPU machine install your own torch build into .venv first (requirements.txt keeps a range).
PY := .venv/bin/python
STAMP := .venv/.installed-$(shell cat requirements.txt requirements-extra.txt | cksum | cut -d' ' -f1)

$(STAMP): requirements.txt requirements-extra.txt
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -r requirements.txt -r requirements-extra.txt pytest
	rm -f .venv/.installed-* && touch $@

.PHONY: install demo test bench clean
install: $(STAMP)

demo: $(STAMP)
	$(PY) demo.py

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench.py --quick

clean:
	rm -rf runs .cache
