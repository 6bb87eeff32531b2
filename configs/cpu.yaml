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
  epochs: 8                  # roads test max-F1 after 2/4/6/8 epochs at lr 1e-3: 0.81/0.85/0.87/0.90 (Scan
  lr: 1.0e-3                 # Context: 0.88); 5e-4 reaches 0.75 after 4 epochs, 2e-3 0.78 after 6. The small
                             # network starts from random weights (no ImageNet trunk)
  eval_every: 0
  num_threads: 2             # the one offline model of every run with this preset, whatever its own threads (the
                             # F1s above are 1-thread; with 2 threads 8 epochs give 0.855: another sum order)
channels_last: true          # NHWC convolutions: oneDNN trains this network 1.5x faster on CPU than NCHW
ocl:
  stream_batch: 2            # one optimiser step per 2 scans (the paper network steps every scan)
synthetic:
  world:
    azimuth_scale: 0.2       # a fifth of the native horizontal resolution: 5x fewer rays per scan (the world
                             # then takes about 1.7 GB on disk)
