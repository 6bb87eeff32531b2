# make demo: the full six-environment synthetic protocol on a 2-core CPU with the quick preset (the CPU network,
# one optimiser step per 4 scans): the settings of `make quick` at seed 0 (its numbers differ in the last bits,
# then more, because the demo runs on 2 torch threads and a sweep worker on 1).
_base_: quick.yaml
run_dir: runs/demo/oclplace
