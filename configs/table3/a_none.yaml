# Table III [a] (Sec. VI-C): OCLPlace ablation at M = 500, loop-aware mining off,
# memory forgetting off, hardness-aware consolidation off.
method: {name: oclplace}
memory: {size: 500}
methods:
  oclplace: {loop_aware_mining: false, memory_forgetting: false, hardness_consolidation: false}
