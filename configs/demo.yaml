# make demo: the full six-environment synthetic protocol on a 2-core CPU with the quick preset (the CPU network,
# one optimiser step per 4 scans): the settings of `make quick` at seed 0, on every core. make quick's runs
# have 1 torch thread each (2 workers), and the thread count changes the numbers, so its seed 0 differs;
# `num_threads=1` here gives make quick's seed 0.
_base_: quick.yaml
run_dir: runs/demo/oclplace
