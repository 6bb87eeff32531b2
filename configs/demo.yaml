# make demo: the full six-environment synthetic protocol with the CPU preset on a 2-core CPU.
_base_: cpu.yaml
run_dir: runs/demo/oclplace
