# The joint upper bound (not in the paper's Table II; the usual continual-learning reference row): from the
# offline model every method starts from, the online methods' training step on every environment's training
# sequence at once (methods/joint.py; methods.joint.epochs), then evaluated unchanged after every step. No
# online learning; memory.size sets only how many frames each batch mines its negatives from.
method: {name: joint}
