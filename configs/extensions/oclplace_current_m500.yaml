# Beyond the paper: OCLPlace at M = 500 with half of each batch's anchors from the newest stream pairs, as in
# ER (methods.er.replay_ratio = 0.5), and the other half from the memories in the paper's 1:1 of STM and LTM.
# Tests what the current pairs that ER trains on (and OCLPlace does not) add on the synthetic protocol
# (REPRODUCE.md, Beyond the paper). Tables II and III leave such runs out; `tables.py --steps` shows them.
method: {name: oclplace}
memory: {size: 500}
methods:
  oclplace: {current_share: 0.5, ltm_share: 0.25}
