# Table III [d] (Sec. VI-C): OCLPlace ablation at M = 500, loop-aware mining on,
# memory forgetting on, hardness-aware consolidation on.
method: {name: oclplace}
memory: {size: 500}
methods:
  oclplace: {loop_aware_mining: true, memory_forgetting: true, hardness_consolidation: true}
