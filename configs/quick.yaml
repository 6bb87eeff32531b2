# Quick mode (python sweep.py --quick): the CPU preset with one optimiser step per 4 scans instead of 2, which
# halves the training time so Table II at M = 200 x 2 seeds fits in under an hour on 2 cores (REPRODUCE.md).
_base_: cpu.yaml
ocl:
  stream_batch: 4
