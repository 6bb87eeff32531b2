# CPU preset: the same code path as the paper network, scaled so a 2-core laptop runs the whole protocol.
# 65x65 images (±40 m at 1.25 m/px), 4 REM rotations, a quarter of the channels (conv1/layer1 16,
# layer2 32), 16 NetVLAD clusters -> 512-D descriptors (paper: 201x201, 8 rotations, 8192-D).
bev:
  pixel_m: 1.25
model:
  rotations: 4
  width: 16
  num_clusters: 16
pretrain:
  epochs: 16                 # roads test max F1 on world v4 (1 thread) after 8/12/14/16/20 epochs with negatives
  neg_radius_m: 10.0         # beyond 10 m: 0.83/0.87/0.92/0.93/0.93 (Scan Context: 0.88); beyond 7 m (the paper
  lr: 1.0e-3                 # network's official radius) 8 epochs gave 0.77. Frames are 2 m apart, so negatives at
                             # 7-10 m are the same street a few metres on. 10 m is the online tau_neg. The small
                             # network starts from random weights (no ImageNet trunk)
  eval_every: 0
  num_threads: 2             # the one offline model of every run with this preset, whatever its own threads
channels_last: true          # NHWC convolutions: oneDNN trains this network 1.5x faster on CPU than NCHW
ocl:
  stream_batch: 2            # one optimiser step per 2 scans (the paper network steps every scan)
synthetic:
  world:
    azimuth_scale: 0.2       # a fifth of the native horizontal resolution: 5x fewer rays per scan (the world
                             # then takes 1.8 GB (1.7 GiB) on disk)
