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
  epochs: 4
  lr: 5.0e-4                 # the small network starts from random weights (no ImageNet trunk): 1e-4
                             # reaches roads test max-F1 0.26 after 4 epochs, 5e-4 reaches 0.67
  eval_every: 0
ocl:
  stream_batch: 2            # one optimiser step per 2 scans (the paper network steps every scan)
synthetic:
  world:
    azimuth_scale: 0.2       # a fifth of the native horizontal resolution: 5x fewer rays per scan (the world
                             # then takes about 1.7 GB on disk)
