# The joint upper bound (not in the paper's Table II; the usual continual-learning reference row): one
# offline model trained on every environment's training sequence together, evaluated unchanged after every
# step. No online learning, so the memory size does not matter.
method: {name: joint}
pretrain: {environments: all}
