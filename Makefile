# Two commands: `make demo` (the main job on the embedded synthetic world) and `make test`.
# Both create .venv when missing and install what they need. torch is pinned (torch==2.13.0, the CPU build
# on the project's CI index) only where .venv has none: install your own build into .venv first to keep it
# (requirements.txt keeps a range).
PY := .venv/bin/python
STAMP := .venv/.installed-$(shell cat requirements.txt requirements-extra.txt | cksum | cut -d' ' -f1)

$(STAMP): requirements.txt requirements-extra.txt
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -r requirements.txt -r requirements-extra.txt pytest
	rm -f .venv/.installed-* && touch $@

.PHONY: install demo slam-demo test bench bench-gpu quick paper-cpu clean
install: $(STAMP)

demo: $(STAMP)
	$(PY) demo.py

# OCLPlace as the online loop detector of a SLAM front end (slam_demo.py). KISS-ICP and MapClosures are
# optional: `.venv/bin/pip install kiss-icp map-closures` (map-closures declares numpy < 2.3, so they stay out
# of requirements-extra.txt); without them the demo uses the ground-truth poses as odometry and leaves the
# MapClosures row out.
slam-demo: $(STAMP)
	$(PY) slam_demo.py configs/cpu.yaml num_threads=1 --envs campus

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench.py --quick

# The GPU check (issue: paper preset on CUDA): the CUDA tests, descriptor and online-step benchmarks on the
# device (bench_gpu.json), then the paper-preset synthetic protocol at 0.07 of its length end to end
# (runs/bench_gpu/results.json, time_s). Install a CUDA torch build into .venv first, or, with a system Python
# that holds one, the other requirements and pytest: make bench-gpu PY=python3 STAMP=
bench-gpu: $(STAMP)
	$(PY) -m pytest tests/test_cuda.py -m cuda
	$(PY) bench.py --only descriptor,online,loop_closure --out bench_gpu.json
	rm -rf runs/bench_gpu  # timed from the start every time, never resumed
	$(PY) run_ocl.py device=cuda synthetic.world.length_scale=0.07 run_dir=runs/bench_gpu progress=false

# Quick mode (REPRODUCE.md): Table II at M = 500 x 3 seeds with the Scan Context, source-only and joint rows,
# Fig. 2, Fig. 3 and the heatmaps on the synthetic world with configs/quick.yaml, the benchmark's design
# targets checked on its runs and their run time. Rerunning skips finished runs.
quick: $(STAMP)
	$(PY) sweep.py --quick
	$(PY) tables.py runs/quick --paper --out runs/quick/tables.md
	$(PY) tables.py runs/quick --benchmark --out runs/quick/benchmark.md
	$(PY) tables.py runs/quick --cost --out runs/quick/cost.md
	$(PY) plots.py fig3 runs/quick --memory-size 500 --out figures/quick
	$(PY) plots.py heatmaps runs/quick --out figures/quick
	$(PY) plots.py fig2 configs/cpu.yaml --out figures/quick

# The full synthetic Table II (31 configs) and Table III (6 rows) x 5 seeds with the CPU network
# (configs/cpu.yaml), then every table and figure: about 17 hours on 2 cores (REPRODUCE.md, Cost).
# Row [d] is Table II's OCLPlace at M = 500 (the same config), so the Table III sweep leaves it out.
paper-cpu: $(STAMP)
	$(PY) sweep.py "configs/table2/*.yaml" --preset configs/cpu.yaml --workers 2 --name table2_cpu
	$(PY) sweep.py $(filter-out configs/table3/d_all.yaml,$(wildcard configs/table3/*.yaml)) \
	    --preset configs/cpu.yaml --workers 2 --name table3_cpu
	$(PY) tables.py runs/table2_cpu runs/table3_cpu --paper --out runs/tables_cpu.md
	$(PY) tables.py runs/table2_cpu runs/table3_cpu --latex --out runs/tables_cpu.tex
	$(PY) plots.py fig3 runs/table2_cpu --memory-size 500 --out figures/cpu
	$(PY) plots.py heatmaps runs/table2_cpu runs/table3_cpu --out figures/cpu
	$(PY) plots.py fig2 configs/cpu.yaml --out figures/cpu

clean:
	rm -rf runs .cache
