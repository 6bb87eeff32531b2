# Table II (Sec. VI-B): LwF [26] with memory size M = 100. Deltas from configs/default.yaml only;
# the protocol is an override (protocol=real real.data_root=/data). Run: python sweep.py configs/table2/*.yaml
method: {name: lwf}
memory: {size: 100}
