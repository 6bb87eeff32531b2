# Quick mode (python sweep.py --quick): the CPU preset with one optimiser step per 4 scans instead of 2, which
# halves the online training time (REPRODUCE.md, Quick mode, has what make quick runs and its cost).
_base_: cpu.yaml
ocl:
  stream_batch: 4
