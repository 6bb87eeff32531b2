"""Offline pre-training (train_offline.py): tuple mining on hand-placed frames, the random-rotation
augmentation, and one epoch that really updates the weights."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import train_offline

REPO = Path(__file__).resolve().parents[1]


# ==== mine_tuples: positives, hardest negatives, skipped frames ====

# Seven frames on the x axis (m). pos_r 2 m, neg_r 5 m, k 2. Frames 0, 1 and 4, 5 are pairs 1 m apart;
# frame 2 is exactly pos_r from 1 and 3 (not a positive: strict <) and in the grey zone of 0; frame 3 is
# exactly neg_r from 0 (not a negative: strict >); frame 6 is alone.
X_M = [0.0, 1.0, 3.0, 5.0, 12.0, 13.0, 30.0]
# 1-D descriptors: the frames near 0 (1, 2, 3) are its closest in descriptor space, so they would be picked
# if they were allowed to compete; among the true negatives the order (6, then 4, then 5) differs from both
# the index order and the geometric order, so only a descriptor-space sort gives it.
Z = [0.0, 0.1, 0.2, 0.3, 1.5, 2.5, 1.0]


def frames(xs, zs):
    positions = np.column_stack([xs, np.zeros(len(xs)), np.zeros(len(xs))]).astype(np.float64)
    desc = np.column_stack([zs, np.zeros(len(zs))]).astype(np.float32)
    return desc, positions


def mined(desc, positions, pos_r, neg_r, k, seed=0, **kw):
    out = train_offline.mine_tuples(desc, positions, pos_r, neg_r, k, np.random.default_rng(seed), **kw)
    return [(q, p, n.tolist()) for q, p, n in out]


def test_mine_tuples_hand_built():
    desc, positions = frames(X_M, Z)
    # by hand (d = descriptor distance to the query, true negatives only):
    #   0: positive 1 (frame 2 at 3 m is grey, frame 3 at 5 m = neg_r is masked); negatives 4, 5, 6 with
    #      d 1.5, 2.5, 1.0 -> nearest two [6, 4]
    #   1: positive 0 (frame 2 at exactly 2 m is not one); negatives 4, 5, 6 (d 1.4, 2.4, 0.9) -> [6, 4]
    #   2, 3: no frame strictly within 2 m -> skipped
    #   4: positive 5; negatives 0, 1, 2, 3, 6 (d 1.5, 1.4, 1.3, 1.2, 0.5) -> [6, 3]
    #   5: positive 4; negatives 0, 1, 2, 3, 6 (d 2.5, 2.4, 2.3, 2.2, 1.5) -> [6, 3]
    #   6: no positive other than itself -> skipped
    expected = [(0, 1, [6, 4]), (1, 0, [6, 4]), (4, 5, [6, 3]), (5, 4, [6, 3])]
    assert mined(desc, positions, 2.0, 5.0, 2) == expected
    # rows processed 2 at a time: the query index is the chunk offset plus the row, the same tuples
    assert mined(desc, positions, 2.0, 5.0, 2, chunk=2) == expected


def test_mine_tuples_skips_frames_with_fewer_than_k_negatives():
    # two pairs 10 m apart: each frame has its partner as positive and exactly the other pair as negatives
    desc, positions = frames([0.0, 1.0, 10.0, 11.0], [0.0, 0.1, 0.5, 0.7])
    assert mined(desc, positions, 2.0, 5.0, 2) == [(0, 1, [2, 3]), (1, 0, [2, 3]), (2, 3, [1, 0]), (3, 2, [1, 0])]
    assert mined(desc, positions, 2.0, 5.0, 3) == []  # 2 valid negatives < k: topk would pad with masked frames


def test_mine_tuples_draws_the_positive_among_the_others_within_pos_r():
    # frame 0 has two positives (1 and 2, 1 m away); over many draws both come up, and never frame 0 itself
    desc, positions = frames([0.0, 1.0, -1.0, 20.0, 30.0], [0.0, 0.1, 0.2, 0.5, 0.6])
    drawn = {next(p for q, p, _ in mined(desc, positions, 1.5, 5.0, 2, seed=s) if q == 0) for s in range(40)}
    assert drawn == {1, 2}


# ==== random_rotate: each image its own angle in [0, 360), about the centre ====

def blob_images(b: int) -> torch.Tensor:
    """(b, 1, 33, 33): a 3x3 bright square 9 px right of the centre pixel (16, 16)."""
    x = torch.zeros(b, 1, 33, 33)
    x[:, :, 15:18, 24:27] = 1.0
    return x


def centroid_polar(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image: distance (px) and angle (rad) of the intensity centroid about the centre pixel."""
    rows, cols = torch.meshgrid(torch.arange(33.0) - 16, torch.arange(33.0) - 16, indexing='ij')
    w = x[:, 0]
    mass = w.sum((1, 2))
    cx, cy = (w * cols).sum((1, 2)) / mass, (w * rows).sum((1, 2)) / mass
    return torch.hypot(cx, cy), torch.atan2(cy, cx)


def test_random_rotate_turns_each_image_by_its_own_angle():
    x = blob_images(64)
    gen = torch.Generator().manual_seed(0)
    y = train_offline.random_rotate(x, gen)
    assert y.shape == x.shape
    radius, angle = centroid_polar(y)
    # a rotation about the centre keeps the blob 9 px away (bilinear blur moves the centroid < 1 px)
    assert torch.allclose(radius, torch.full_like(radius, 9.0), atol=1.0)
    # 64 uniform angles in [0, 360): every quadrant is hit; an angle scaled by 0 leaves all of them at 0 rad
    # (the input), and one in [0, 90) would fill a single quadrant
    quadrants = set(((angle % (2 * math.pi)) // (math.pi / 2)).long().tolist())
    assert quadrants == {0, 1, 2, 3}
    moved = (y - x).abs().flatten(1).amax(1)
    assert (moved > 0.5).float().mean() > 0.9  # almost every image differs from the original
    # the generator advances: the next call turns the same images by other angles
    assert not torch.allclose(train_offline.random_rotate(x, gen), y)


# ==== one epoch changes the weights (opt.step() is reached) ====

def train(cache: Path, run_dir: Path, epochs: int) -> dict:
    cmd = [sys.executable, 'train_offline.py', 'configs/debug.yaml', f'cache_dir={cache}', 'synthetic.order=[roads]',
           f'pretrain.run_dir={run_dir}', f'pretrain.epochs={epochs}', 'pretrain.kmeans_init=false']
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f'{cmd} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}'
    return torch.load(run_dir / 'model.pth', weights_only=True)['model']


def test_one_epoch_of_offline_training_changes_the_weights(tmp_path):
    # ~35 s on one busy core: two runs of the debug world's roads environment sharing one cache
    from models.bevplace import build_model
    from utils.config import load_config
    before = train(tmp_path / 'cache', tmp_path / 'e0', 0)  # the seeded initial model, untouched
    after = train(tmp_path / 'cache', tmp_path / 'e1', 1)
    # parameters only: BatchNorm running statistics change in any train-mode forward pass, even with no
    # optimiser step, so they would hide a missing opt.step()
    params = [n for n, _ in build_model(load_config(['configs/debug.yaml'])['model']).named_parameters()]
    assert params and set(params) <= set(before)
    changed = [n for n in params if not torch.equal(before[n], after[n])]
    assert changed, 'one epoch of training left every weight as initialised'
