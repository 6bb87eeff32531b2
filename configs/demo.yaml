# make demo: the full six-environment synthetic protocol on a 2-core CPU with the quick preset (the CPU network,
# one optimiser step per 4 scans): the settings of `make quick` at seed 0. Its numbers equal a sweep's seed-0
# run when that ran alone on 2 torch threads (a cell's first wave); a sweep worker on 1 thread gives others.
_base_: quick.yaml
run_dir: runs/demo/oclplace
