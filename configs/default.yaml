# oclplace: every key the code reads, with its unit and allowed values. Experiment files hold only deltas
# (README.md, "Configuration"); CLI overrides look like `ocl.lr=1e-4`. Values here are the paper's (Sec. V-F).

seed: 0                      # int >= 0; seeds python, numpy and torch through utils.seed.seed_everything
device: auto                 # auto | cpu | cuda  (auto = cuda when available)
run_dir: runs/default        # str; resolved config, log, checkpoints and results of this run go here
cache_dir: .cache            # str; synthetic world, BEV caches and shared pre-trained checkpoints
num_threads: 0               # int >= 0; torch CPU threads, 0 = torch's default
progress: true               # bool; tqdm progress bars
precision: fp32              # fp32 | tf32 | bf16: CUDA TF32 products, or bf16 autocast of every forward (GPU;
                             # CPUs with AVX512_BF16/AMX: faster training steps, DESIGN.md Performance)
channels_last: false         # bool; NHWC network inputs and weights (faster convolutions on GPUs and oneDNN)

protocol: synthetic          # synthetic | real: which environment block below the run uses

bev:                         # BEVPlace++ geometry (official datasets/gen_bev_images.py); per-env keys refine it
  range_m: 40.0              # float > 0, m; crop |x|, |y| < range_m before voxelising
  voxel_m: 0.4               # float > 0, m; voxel-centroid downsampling size
  pixel_m: 0.4               # float > 0, m/px; image is 2*round(range/pixel)+1 pixels square (201)
  density_cap: 10            # int >= 1; points per pixel at which the density image saturates (Eq. 3)
  height_clip_m: 20.0        # float > 0, m; H_max clip of the height image (Eq. 6)

model:                       # BEVPlace++ (REM + ResNet-34 conv1..layer2 + NetVLAD)
  rotations: 8               # int >= 1; REM rotations (multiples of -360/rotations degrees)
  width: 64                  # int >= 1; channels of conv1/layer1 (layer2 = 2*width); 64 = official network
  num_clusters: 64           # int >= 1; NetVLAD clusters; descriptor dim = num_clusters * 2 * width (8192)
  imagenet: ''               # str; torchvision resnet34 ImageNet state dict file for the trunk ('' = random)

pretrain:                    # train_offline.py: BEVPlace++ recipe on the first environment's train sequence
  checkpoint: ''             # str; skip training and start the online protocol from this file (ours or official)
  run_dir: runs/pretrain     # str; where train_offline.py writes (its own folder: run_ocl.py runs use run_dir)
  seed: 0                    # int >= 0; seeds offline training only: the seeds (`seed`) of one setting share one
                             # offline model, as every run of the paper starts from one KITTI 00 model
  environments: first        # first | all; train on the first environment (the paper) or on every environment's
                             # train sequence together (train_offline.py; the `joint` row does it after `first`)
  epochs: 8                  # int >= 0; passes over all queries, negatives re-mined from fresh descriptors each epoch
  lr: 1.0e-4                 # float > 0; Adam learning rate, no decay, no schedule
  batch_tuples: 4            # int >= 1; (query, positive, negatives) tuples per optimiser step
  negatives: 10              # int >= 1; hardest negatives per query (lazy triplet max over them)
  pos_radius_m: 5.0          # float > 0, m; positives closer than this (query excluded)
  neg_radius_m: 7.0          # float > 0, m; negatives farther than this (official code; paper text says 5)
  margin: 0.3                # float >= 0; lazy triplet margin
  rotate_aug: true           # bool; random rotation of every training image in [0, 360) degrees
  kmeans_init: true          # bool; NetVLAD centroids from k-means on local features before training
  max_queries: 0             # int >= 0; cap on queries per epoch (0 = all)
  eval_every: 1              # int >= 0; epochs between test-set evaluations in the log (0 = last epoch only)
  num_threads: 0             # int >= 0; torch CPU threads of offline training (0: train_offline.py takes num_threads,
                             # run_ocl.py's shared model every usable core). The count sets the order of the
                             # gradient sums, so the model: the cache key holds it, never the run's own num_threads

ocl:                         # run_ocl.py: the online protocol (Sec. V-D)
  stream_batch: 1            # int >= 1; frames delivered per observe() call
  steps_per_batch: 1         # int >= 1; optimiser steps after each stream batch (once the memory can form a batch)
  batch_size: 8              # int >= 1; training triplets per optimiser step (current + replay)
  lr: 1.0e-4                 # float > 0; Adam learning rate of the online updates
  ckpt_every: 100            # int >= 0; stream frames between mid-environment checkpoints, and joint's training
                             # steps between mid-fit ones (0 = boundaries only)
  eval_batch: 32             # int >= 1; images per forward pass when embedding test sequences

memory:                      # shared by every method that stores data (Sec. IV-B, V-F)
  size: 500                  # int >= 2, even; M, items in the STM (M/2 query-positive pairs), per LTM unit
  tau_min_m: 0.5             # float >= 0, m; a pair needs tau_min <= |p_q - p_p|
  tau_pos_m: 5.0             # float > 0, m; ... <= tau_pos (also the positive radius of mining, Eq. 14)
  tau_neg_m: 10.0            # float >= 0, m; negatives lie beyond this (Eq. 9, negative mining)
  negatives: 3               # int >= 1; K hardest negatives per anchor
  margin: 0.3                # float >= 0; delta of the lazy triplet loss (Eq. 17) and of the hardness score (Eq. 11)
  refresh_every: 200         # int >= 1; frames between re-embeddings of the stored images (feature refreshing)

method:
  name: oclplace             # str; a key of methods/__init__.py METHODS (source_only, finetune, er, ...) or
                             # of its REFERENCE_ROWS (scan_context: no network, no online learning)

methods:                     # one block per method; a method reads only its own block
  source_only: {}            # no online learning: the offline model is evaluated after every step
  joint:                     # the upper bound: the offline model trained on every environment's training sequence
                             # at once with the online methods' step (methods/joint.py), no online learning
    epochs: 3                # int >= 1; passes over every pair of every environment as anchors
  finetune: {}               # Sec. V-C; STM cleared at each boundary, ocl.batch_size STM anchors, no extra keys
  lwf:                       # Sec. V-C [26]; KL(softmax(f_old/T) || softmax(f_new/T)) over descriptor dims
    weight: 100.0            # float >= 0; lambda of the KL term (InCloud config/default.yaml incremental.weight)
    temperature: 2.0         # float > 0; softmax temperature T (InCloud losses/inc_loss.py LwF; avalanche T=2)
  ewcpp:                     # Sec. V-C [27]; penalty weight * sum F_hat (theta - theta*)^2, F_hat = F / max F
    weight: 1000.0           # float >= 0; lambda. agem's EWC uses 10 (RWalk 1), but with unit-norm descriptors the
                             # penalty is then ~1e-3 and EWC++ equals finetune; measured on the CPU-preset demo
                             # of the first synthetic protocol (seed 0; not re-checked on v2): 1000 gives
                             # mF1 38.9 / F 2.0 vs finetune 40.8 / 12.1
    alpha: 0.9               # float in (0, 1]; EMA weight of the newest mean g^2 (agem FISHER_EMA_DECAY)
    update_every: 10         # int >= 1, optimiser steps; g^2 averaged over this many steps per EMA update
                             # (agem FISHER_UPDATE_AFTER; 1 = avalanche RWalkPlugin's per-step update)
  agem:                      # Sec. V-C [28]; projection against a memory-batch gradient, current batch = recent
    ref_batch: 0             # int >= 0; memory anchors of g_ref (0 = ocl.batch_size: equal settings, not the
                             # official 256, which would make A-GEM see 32x more data per step)
  er:                        # Sec. V-C [29]; reservoir memory of pairs over the whole stream
    replay_ratio: 0.5        # float in [0, 1]; share of replay anchors in each batch (1:1, mammoth er.py)
  incloud:                   # Sec. V-C [18]; ER + structure-aware angular distillation, env-balanced memory
    replay_ratio: 0.5        # float in [0, 1]; as er (the paper integrates InCloud's loss with ER)
    weight: 110.0            # float >= 0; lambda (InCloud scripts/train_MinkLoc3D_InCloud_*step.sh; 100 in its
                             # config/default.yaml); constant: no epochs, so no constraint relaxation
    margin: 0.0002           # float >= 0; m subtracted from each SmoothL1 angle term (InCloud config/default.yaml)
  oclplace:                  # Sec. IV
    tau_hard: 0.15           # float; hardness above which a triplet goes to the LTM (Alg. 1 line 13)
    pca_dim: 64              # int >= 1; D', PCA dimension of the hardness computation (Eq. 7)
    forget_every: 50         # int >= 1; frames between memory-forgetting passes (Alg. 1)
    gamma_s: 30.0            # float >= 0, s; minimum time gap of a loop-closure positive (Eq. 15)
    ltm_share: 0.5           # float in [0, 1]; share of each training batch drawn from the LTM
    ltm_budget: 0            # int >= 0; global LTM budget in triplets after each environment (0 = memory.size)
    current_share: 0.0       # float in [0, 1], ltm_share + current_share <= 1; not in the paper (0 = the paper):
                             # share of each batch's anchors taken from the newest stream pairs, as in ER
    loop_aware_mining: true  # bool; off: the positive is always the stored partner (plain pair replay)
    memory_forgetting: true  # bool; off: the STM is a pure reservoir (no hardness pruning)
    hardness_consolidation: true  # bool; off: the LTM is filled with uniformly drawn STM triplets and the
                                  # budgeted pass downsamples uniformly instead of by hardness
  scan_context:              # reference row, no network (Kim & Kim, IROS 2018; models/scan_context.py):
                             # run_ocl.py evaluates it once, eval.py --scan-context prints it
    rings: 20                # int >= 1; N_r, rings of the polar grid
    sectors: 60              # int >= 1; N_s, sectors (one column shift = 360/sectors degrees of yaw)
    max_range_m: 80.0        # float > 0, m; horizontal radius of the grid (points beyond are dropped)
    lidar_height_m: 2.0      # float, m; added to z so the ground is near 0 (heights below 0 count as 0)
    voxel_m: 0.5             # float >= 0, m; voxel-centroid downsampling before binning (0 = off)
    num_candidates: 10       # int >= 1; nearest ring keys compared in full (authors: NUM_CANDIDATES_FROM_TREE)

loop_closure:                # loop_closure.py / slam_demo.py: online loop detection inside a SLAM pipeline
  environment: ''            # str; environment whose BEV kind and z crop the scans get ('' = the protocol's first)
  exclusion_s: 30.0          # float >= 0, s; a query never matches frames newer than its stamp - exclusion_s
  threshold: 1.0             # float >= 0; a candidate is a closure when its L2 descriptor distance is <= this
                             # (descriptors are unit vectors: distances lie in [0, 2])
  top_k: 3                   # int >= 1; nearest database frames per query that the threshold and verification see
  odometry: auto             # auto | kiss_icp | given: poses of scans added without one (auto: KISS-ICP when
                             # installed); given: every scan needs its pose
  kiss_icp: {max_range_m: 100.0, voxel_m: 1.0, max_points_per_voxel: 20}  # KISS-ICP: max range and voxel
                             # size (float > 0, m), points kept per map voxel (int > 0; its default 20,
                             # fewer for a dense, slow handheld stream: a registration's cost grows with it)
  learning: background       # frozen | sync | background: online learning after each answer (sync: inline,
                             # reproducible; background: a worker thread, frames skipped when it falls behind)
  learn_loops: true          # bool; closures verified by ICP become loop positives of the learner (slam/learner.py;
                             # none while verify.enabled is off)
  publish_every: 10          # int >= 1, optimiser steps; the query network takes the learner's weights this
                             # often and the database is re-embedded with them
  max_lag_frames: 50         # int >= 1; frames the background learner may have queued; later ones are skipped
  report_window: 100000      # int >= 1, scans; latency() and lag() cover the last this many (memory that stops
                             # growing: 80 bytes per scan; 100 000 is 2.8 h at 10 Hz)
  verify:                    # geometric verification: point-to-point ICP of the two scans (slam/icp.py)
    enabled: true            # bool; off: every accepted candidate counts as verified, and none is learnt as a loop
    voxel_m: 1.0             # float > 0, m; voxel size of the stored scans
    max_range_m: 40.0        # float > 0, m; horizontal range of the stored scans (the BEV's crop)
    ground_m: 0.5            # float >= 0, m; points this close above the scan's ground (10th height percentile)
                             # are dropped: the ground plane fits in any two scans
    max_points: 3000         # int >= 3; points kept per stored scan (fixed stride)
    iterations: 20           # int >= 1; ICP steps, correspondence distance max_corr_m -> inlier_m
    max_corr_m: 3.0          # float > 0, m; first correspondence distance (lateral offsets of a revisit)
    inlier_m: 0.6            # float > 0, m; last correspondence distance and the inlier radius of fitness
    min_fitness: 0.5         # float in [0, 1]; share of query points within inlier_m of the match scan
    max_rmse_m: 0.45         # float > 0, m; RMS distance of those inliers (1 m voxel centroids of one surface
                             # differ by ~0.3 m RMS between two scans: this rejects only loose fits)
    max_translation_m: 10.0  # float >= 0, m; a verified closure lies at most this far from its match

synthetic:                   # the embedded LiDAR world (datasets/synthetic); protocol order below
  order: [roads, campus, city, garden, forest, aerial]  # non-empty, each environment once
  world:                     # generation settings passed to datasets.synthetic.generate_world
    seed: 0                  # int >= 0; the world's own seed (independent of the run seed)
    length_scale: 1.0        # float > 0; multiplier on trajectory lengths (tests use ~0.1)
    frame_spacing_m: 2.0     # float > 0, m; travel between saved scans
    azimuth_scale: 1.0       # float in (0, 1]; fraction of each sensor's native horizontal resolution
    noise_scale: 1.0         # float >= 0; multiplier on each sensor's range noise (0 = exact ranges)
    dropout_prob: 0.01       # float in [0, 1); share of returns lost at random
    workers: 2               # int >= 1; processes generating environments in parallel
  environments:              # z_range_m > 0 or null, aggregate >= 1, eval radii and exclusion_s >= 0, min_support
                             # int >= 1: a revisit query with fewer searchable frames within the radius is left out
                             # of every count (metrics.marginal_revisits; 3 here, so every scored revisit has a
                             # few frames to find, 1 on the real data as in the paper)
    roads:   {bev: density, z_range_m: null, aggregate: 1, eval: {revisit_radius_m: 5.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3}}
    campus:  {bev: density, z_range_m: null, aggregate: 1, eval: {revisit_radius_m: 5.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3}}
    city:    {bev: density, z_range_m: null, aggregate: 1, eval: {revisit_radius_m: 5.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3}}
    garden:  {bev: density, z_range_m: null, aggregate: 1, eval: {revisit_radius_m: 5.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3}}
    forest:  {bev: density, z_range_m: null, aggregate: 1, eval: {revisit_radius_m: 5.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3}}
    aerial:  {bev: height, z_range_m: 200.0, aggregate: 10, eval: {revisit_radius_m: 10.0, fp_radius_m: null, exclusion_s: 30.0, min_support: 3},
              scan_context_height_m: 47.0}  # aerial only: Scan Context's lidar_height_m (45 m flight altitude + 2 m)

# Evaluation settings of the real datasets (the paper states none): revisit radius 5 m and a 20 m false-
# positive radius with a grey zone between (LoGG3D-Net eval_sequence.py / InCloud eval_singlesession.py);
# exclusion 30 s on KITTI (LoGG3D-Net), 90 s on the others (InCloud's MulRan protocol), 300 s on Wild-Places
# (its intra-sequence evaluation); MARS-LVIG uses 10 m because the UAV sees a wider footprint. Frames are
# subsampled every 1 m of travel (the paper gives no rate; FreSCo/HeLiPR use 2-5 m keyframes).
real:                        # the paper's datasets in their native layouts (README "Real datasets")
  data_root: ''              # str; folder holding kitti/, nclt/, helipr/, botanic/, wildplaces/, mars/
  max_skip_share: 0.2        # float in [0, 1]; a sequence losing more of its scans (or points) is an error
  order: [kitti, nclt, helipr, botanic, wildplaces, mars]  # non-empty, each environment once
  environments:              # loader: kitti | nclt | helipr | botanic | wildplaces | mars; path below data_root;
                             # subsample_m >= 0 and the rest as under synthetic.environments
    kitti:      {loader: kitti,      path: kitti,      train: '00',         test: ['02', '08'],                 bev: density, z_range_m: null, aggregate: 1,  subsample_m: 1.0, eval: {revisit_radius_m: 5.0,  fp_radius_m: 20.0, exclusion_s: 30.0, min_support: 1}}
    nclt:       {loader: nclt,       path: nclt,       train: '2013-02-23', test: ['2012-09-28', '2012-11-16'], bev: density, z_range_m: null, aggregate: 1,  subsample_m: 1.0, eval: {revisit_radius_m: 5.0,  fp_radius_m: 20.0, exclusion_s: 90.0, min_support: 1}}
    helipr:     {loader: helipr,     path: helipr,     train: KAIST04,      test: [KAIST06],                    bev: density, z_range_m: null, aggregate: 1,  subsample_m: 1.0, eval: {revisit_radius_m: 5.0,  fp_radius_m: 20.0, exclusion_s: 90.0, min_support: 1}}
    botanic:    {loader: botanic,    path: botanic,    train: '1005_00',    test: ['1006_01', '1008_03'],       bev: density, z_range_m: null, aggregate: 1,  subsample_m: 1.0, eval: {revisit_radius_m: 5.0,  fp_radius_m: 20.0, exclusion_s: 90.0, min_support: 1}}
    wildplaces: {loader: wildplaces, path: wildplaces, train: V-01,         test: [V-04, K-04],                 bev: density, z_range_m: null, aggregate: 1,  subsample_m: 1.0, eval: {revisit_radius_m: 5.0,  fp_radius_m: 20.0, exclusion_s: 300.0, min_support: 1}}
    mars:       {loader: mars,       path: mars,       train: AMtown02,     test: [AMtown01],                   bev: height,  z_range_m: 200.0, aggregate: 10, subsample_m: 1.0, eval: {revisit_radius_m: 10.0, fp_radius_m: 20.0, exclusion_s: 90.0, min_support: 1},
                 ground_truth: auto, time_offset_s: 0.0, mount: nadir, blind_m: 0.8}  # MARS-LVIG only: ground truth
                             # auto | rtk | tum; the clock of the one in use - the LiDAR clock, s; the Avia's mount:
                             # nadir (top to the nose), nadir_z_aft | nadir_z_left | nadir_z_right, or level
                             # (datasets/mars.py, Mount); points nearer the sensor than blind_m (m, >= 0) are
                             # dropped, as FAST-LIVO2 does for MARS-LVIG (datasets/mars.py, Points)
