"""BEVPlace++ backbone (REIN = REM + NetVLAD), the network OCLPlace trains (paper Sec. V-B, ref. [4]).

Follows the official `REIN.py` (zjuluolun/BEVPlace2):
  REM    for each rotation theta_i = -i*360/rotations deg: bicubic warp of the input (affine_grid/grid_sample,
         align_corners=True, zero padding), the shared ResNet-34 trunk conv1..layer2, a bicubic back-rotation at
         the feature size; element-wise max over rotations; an identity bicubic resampling to (H//4, W//4)
         gives `out1` (and to (H, W) the dense `out2`), L2-normalised over channels at each location.
  NetVLAD softmax assignment by a 1x1 conv, residual aggregation, intra-norm, cluster-major flatten, global L2.
The state dict has the official names (`rem.encoder.<0..5>...`, `pooling.{conv.weight,centroids}`; 98 keys at
width 64), so the official checkpoint loads strictly.

Differences from the official forward, none of which changes eval-mode outputs beyond float rounding:
  * all rotations go through the trunk as one batch (rotation-major) instead of a Python loop;
  * warps by multiples of 90 deg of square maps are torch.rot90 (`_rotate`: the same values, bit for bit);
  * NetVLAD residuals are aggregated with one matmul instead of a loop over clusters;
  * the dense `out2` is computed only with `forward(x, dense=True)`;
  * in train mode one batched pass updates the BatchNorm running statistics once, where the official R
    sequential passes update them R times; the BN momentum is therefore 1 - 0.9^R, which gives the same
    running statistics when the rotated copies have equal batch statistics (they nearly do). Batch statistics
    are pooled over the R rotated copies instead of taken per copy.

PRESETS (keyword arguments of BEVPlace):
  'paper': rotations=8, width=64, num_clusters=64 -> 8192-D, the official network (201 x 201 images);
  'cpu':   rotations=4, width=16, num_clusters=16 -> 512-D, for CPU runs on 65 x 65 images (1.25 m/px).
`build_model(cfg['model'])` builds the network of a config; `embed_images` gives the descriptors of uint8 BEVs.
"""
from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from models.bev import to_network_input
from utils.io import CheckpointError, torch_load

PRESETS = {'paper': dict(rotations=8, width=64, num_clusters=64),
           'cpu': dict(rotations=4, width=16, num_clusters=16)}

_BN_MOMENTUM = 0.1  # torchvision / official per-pass BatchNorm momentum


class BasicBlock(nn.Module):
    """torchvision ResNet BasicBlock: two 3x3 convs, identity or 1x1-conv shortcut (names as torchvision)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


def resnet34_trunk(width: int = 64) -> nn.Sequential:
    """ResNet-34 children[:-4] (conv1, bn1, relu, maxpool, layer1 x3 blocks, layer2 x4 blocks): (B, 3, H, W)
    -> (B, 2*width, ~H/8, ~W/8); 201 -> 26. width=64 is torchvision's resnet34."""
    layer1 = nn.Sequential(*[BasicBlock(width, width) for _ in range(3)])
    layer2 = nn.Sequential(BasicBlock(width, 2 * width, stride=2),
                           *[BasicBlock(2 * width, 2 * width) for _ in range(3)])
    return nn.Sequential(nn.Conv2d(3, width, 7, 2, 3, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True),
                         nn.MaxPool2d(3, 2, 1), layer1, layer2)


def _rotations(angles_deg: tuple[float, ...], batch: int, inverse: bool, ref: torch.Tensor) -> torch.Tensor:
    """(R*batch, 2, 3) rotation-major affine matrices on ref's device/dtype.

    The official warp for angle theta is [[cos(-theta), sin(-theta), 0], [-sin(-theta), cos(-theta), 0]];
    the back-rotation (inverse=True) is the same form with +theta.
    """
    mats = []
    for deg in angles_deg:
        a = math.radians(deg if inverse else -deg)
        mats.append([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0]])
    return torch.tensor(mats, dtype=ref.dtype, device=ref.device).repeat_interleave(batch, dim=0)


def _resample(x: torch.Tensor, theta: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bicubic grid_sample of x (N, C, h, w) on affine_grid(theta (N, 2, 3)) -> (N, C, *size), zero padding."""
    grid = F.affine_grid(theta, [x.shape[0], x.shape[1], *size], align_corners=True)
    return F.grid_sample(x, grid, mode='bicubic', padding_mode='zeros', align_corners=True)


def _rotate(x: torch.Tensor, angles_deg: tuple[float, ...], inverse: bool) -> torch.Tensor:
    """The official warp of each rotation-major block of x (R*B, C, h, w) by its angle -> (R*B, C, h, w).

    With align_corners=True a square map rotated by a multiple of 90 deg samples exactly at pixel centres,
    where the bicubic weights are exactly (0, 1, 0, 0): the warp is then a permutation of pixels, which
    torch.rot90 does without the 16-tap sampling (a quarter of the CPU preset's training step). Other angles
    (the paper's 45 deg steps) keep grid_sample.
    """
    r, (h, w) = len(angles_deg), x.shape[-2:]
    blocks = x.chunk(r)
    out = []
    for deg, block in zip(angles_deg, blocks):
        quarter = (deg if inverse else -deg) / 90.0  # the warp's angle a in quarter turns
        if h == w and quarter == round(quarter):
            out.append(torch.rot90(block, -int(round(quarter)) % 4, dims=(-2, -1)))
        else:
            out.append(_resample(block, _rotations((deg,), block.shape[0], inverse, x), (h, w)))
    return torch.cat(out)


class REM(nn.Module):
    """Rotation-equivariant module: (B, 3, H, W) -> out1 (B, 2*width, H//4, W//4) [, out2 (B, 2*width, H, W)]."""

    def __init__(self, rotations: int = 8, width: int = 64):
        super().__init__()
        if rotations < 1:
            raise ValueError(f'rotations must be >= 1, got {rotations}')
        self.rotations = rotations
        self.angles_deg = tuple(-i * 360.0 / rotations for i in range(rotations))  # not a buffer: not saved
        self.encoder = resnet34_trunk(width)
        for m in self.encoder.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.momentum = 1.0 - (1.0 - _BN_MOMENTUM) ** rotations  # see the module docstring

    def forward(self, x: torch.Tensor, dense: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, _, h, w = x.shape
        r = self.rotations
        # Affine matrices take x's dtype, also for the feature maps: under autocast the trunk's bf16/fp16
        # output would otherwise give a low-precision sampling grid.
        channels_last = x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()
        fmt = torch.channels_last if channels_last else torch.contiguous_format  # kept through the trunk
        stacked = x.unsqueeze(0).expand(r, *x.shape).reshape(r * b, *x.shape[1:])        # (R*B, 3, H, W)
        warped = _rotate(stacked, self.angles_deg, inverse=False).contiguous(memory_format=fmt)
        feats = self.encoder(warped)                                                    # (R*B, C, h', w')
        feats = _rotate(feats, self.angles_deg, inverse=True)
        feats = feats.view(r, b, *feats.shape[1:]).max(dim=0).values                    # (B, C, h', w')
        identity = torch.eye(2, 3, device=x.device, dtype=x.dtype).expand(b, 2, 3)
        out1 = F.normalize(_resample(feats, identity, (h // 4, w // 4)), dim=1)
        out2 = F.normalize(_resample(feats, identity, (h, w)), dim=1) if dense else None
        return out1, out2


class NetVLAD(nn.Module):
    """(B, D, h, w) unit local features -> (B, K*D) global descriptor (soft assignment, intra-norm, L2)."""

    def __init__(self, num_clusters: int = 64, dim: int = 128):
        super().__init__()
        self.num_clusters, self.dim = num_clusters, dim
        self.conv = nn.Conv2d(dim, num_clusters, 1, bias=False)
        self.centroids = nn.Parameter(torch.empty(num_clusters, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        assign = F.softmax(self.conv(x).flatten(2), dim=1)                  # (B, K, N)
        feats = x.flatten(2)                                                # (B, D, N)
        # sum_i a_k(x_i) (x_i - c_k) = sum_i a_k(x_i) x_i - c_k sum_i a_k(x_i)
        vlad = assign @ feats.transpose(1, 2) - assign.sum(-1, keepdim=True) * self.centroids  # (B, K, D)
        vlad = F.normalize(vlad, dim=2)                                     # intra-normalisation
        return F.normalize(vlad.reshape(b, -1), dim=1)                      # cluster-major k*D + c


class BEVPlace(nn.Module):
    """BEVPlace++ REIN: (B, 3, H, W) BEV input (uint8/256, models.bev.to_network_input) ->
    (B, num_clusters * 2 * width) L2-normalised global descriptor.

    width scales the trunk (conv1/layer1 = width, layer2 and NetVLAD dim = 2*width); width=64 is the official
    network. Parameters are drawn from `generator` (default: seed 0), never from the global RNG: torchvision's
    ResNet init for the trunk (Kaiming-normal fan_out convs, unit BN), PyTorch's default Conv2d init for the
    NetVLAD conv and U[0, 1) centroids, as in the official code before k-means initialisation.
    """

    def __init__(self, rotations: int = 8, width: int = 64, num_clusters: int = 64,
                 generator: torch.Generator | None = None):
        super().__init__()
        with torch.device('meta'):  # no default init: every value comes from `generator` below
            self.rem = REM(rotations, width)
            self.pooling = NetVLAD(num_clusters, 2 * width)
        self.to_empty(device='cpu')
        self.reset_parameters(torch.Generator().manual_seed(0) if generator is None else generator)

    @property
    def descriptor_dim(self) -> int:
        return self.pooling.num_clusters * self.pooling.dim

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator) -> None:
        for m in self.rem.encoder.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode='fan_out', nonlinearity='relu', generator=generator)
            elif isinstance(m, nn.BatchNorm2d):
                m.reset_parameters()  # weight 1, bias 0, running mean 0 / var 1, num_batches_tracked 0
        nn.init.kaiming_uniform_(self.pooling.conv.weight, a=math.sqrt(5), generator=generator)
        self.pooling.centroids.uniform_(0.0, 1.0, generator=generator)

    def forward(self, x: torch.Tensor, dense: bool = False) -> torch.Tensor | tuple[torch.Tensor, ...]:
        """Global descriptor (B, K*D); with dense=True the official triple (out1, out2, global)."""
        out1, out2 = self.rem(x, dense)
        desc = self.pooling(out1)
        return (out1, out2, desc) if dense else desc


def build_model(model_cfg: dict) -> BEVPlace:
    return BEVPlace(rotations=model_cfg['rotations'], width=model_cfg['width'],
                    num_clusters=model_cfg['num_clusters'])


def set_precision(precision: str) -> None:
    """Config key `precision`: 'tf32' lets CUDA matrix products and cuDNN convolutions run in TF32 (global
    flags; cuDNN's default is on, which would make 'fp32' not fp32); 'fp32' and 'bf16' turn both off."""
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = precision == 'tf32'


def network_input(images: np.ndarray, device: torch.device, channels_last: bool = False) -> torch.Tensor:
    """uint8 (n, S, S) -> the network's (n, 3, S, S) float input on `device` (NHWC when channels_last)."""
    x = to_network_input(images).to(device, non_blocking=True)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x


def autocast(device: torch.device, precision: str):
    """The forward's context: bf16 autocast when precision == 'bf16', else nothing (fp32 / TF32 flags)."""
    if precision == 'bf16':
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.no_grad()
def embed_images(model: BEVPlace, images: np.ndarray, device: torch.device, batch: int = 32,
                 progress: bool = False, desc: str = 'embed', precision: str = 'fp32',
                 channels_last: bool = False) -> np.ndarray:
    """Global descriptors (N, D) float32 of uint8 BEV images (N, S, S), in eval mode, `batch` at a time
    (bf16 autocast when precision == 'bf16'; NHWC inputs when channels_last)."""
    was_training = model.training
    model.eval()
    out = []
    for s in tqdm(range(0, len(images), batch), desc=desc, disable=not progress, leave=False, unit='batch'):
        x = network_input(np.asarray(images[s:s + batch]), device, channels_last)
        with autocast(device, precision):
            out.append(model(x).float().cpu().numpy())
    model.train(was_training)
    return np.concatenate(out) if out else np.zeros((0, model.descriptor_dim), np.float32)


# ---- weights: official / this repo's checkpoints, torchvision ImageNet trunk, k-means NetVLAD init ----

def _check_fit(own: dict, given: dict, path: str | Path, what: str) -> None:
    missing = sorted(own.keys() - given.keys())
    unexpected = sorted(given.keys() - own.keys())
    shapes = [f'{k} {tuple(given[k].shape)} vs {tuple(own[k].shape)}' for k in own.keys() & given.keys()
              if tuple(given[k].shape) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        parts = [f'{len(v)} {name} (e.g. {v[0]})' for name, v in
                 (('missing', missing), ('unexpected', unexpected), ('shape mismatches', sorted(shapes))) if v]
        raise CheckpointError(f'{path}: does not fit {what}: ' + '; '.join(parts))


def load_weights(model: BEVPlace, path: str | Path) -> dict:
    """Load a checkpoint strictly into model; returns a summary (format, tensor count, scalar metadata).

    Accepts the official BEVPlace++ file ({'state_dict': ..., 'epoch': ...}, 'module.' prefixes stripped),
    this repository's checkpoints ({'model': state_dict, ...} from train_offline.py, {'method': {'model': ...}}
    from run_ocl.py) and a bare state dict.
    """
    ckpt = torch_load(path)
    if not isinstance(ckpt, dict):
        raise CheckpointError(f'{path}: expected a dict, got {type(ckpt).__name__}')
    if isinstance(ckpt.get('method'), dict) and 'model' in ckpt['method']:  # an online-protocol checkpoint
        ckpt = {**{k: v for k, v in ckpt.items() if k != 'method'}, 'model': ckpt['method']['model']}
    fmt = 'official' if 'state_dict' in ckpt else 'repo' if 'model' in ckpt else 'state_dict'
    state = ckpt if fmt == 'state_dict' else ckpt['state_dict' if fmt == 'official' else 'model']
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f'{path}: no state dict of tensors found (format {fmt})')
    state = {k.removeprefix('module.'): v for k, v in state.items()}
    _check_fit(model.state_dict(), state, path, f'a BEVPlace with {model.descriptor_dim}-D descriptors')
    model.load_state_dict(state, strict=True)
    meta = {} if fmt == 'state_dict' else {k: v for k, v in ckpt.items()
                                             if isinstance(v, (int, float, str, bool))}
    return {'format': fmt, 'tensors': len(state), **meta}


def load_torchvision_resnet34(model: BEVPlace, path: str | Path) -> None:
    """Load a torchvision resnet34 state dict file (conv1, bn1, layer1..4, fc) into model.rem.encoder.

    Only conv1, bn1, layer1 and layer2 are used. Files saved before BatchNorm tracked num_batches_tracked
    lack those counters; they are then left at 0.
    """
    state = torch_load(path)
    if not isinstance(state, dict):
        raise CheckpointError(f'{path}: expected a state dict, got {type(state).__name__}')
    rename = {'conv1.': '0.', 'bn1.': '1.', 'layer1.': '4.', 'layer2.': '5.'}
    trunk = {}
    for key, value in state.items():
        for src, dst in rename.items():
            if key.startswith(src):
                trunk[dst + key[len(src):]] = value
    own = model.rem.encoder.state_dict()
    for key in own:
        if key.endswith('num_batches_tracked') and key not in trunk:
            trunk[key] = torch.zeros_like(own[key])
    _check_fit(own, trunk, path, f'the ResNet-34 trunk (width {model.pooling.dim // 2}; torchvision is 64)')
    model.rem.encoder.load_state_dict(trunk, strict=True)


def check_initial_weights(cfg: dict) -> None:
    """Read the weights a run starts from (pretrain.checkpoint, else model.imagenet) into a throwaway network:
    CheckpointError now, naming the file, if one is missing, unreadable or not this network, not after the
    world and the data are built."""
    if cfg['pretrain']['checkpoint']:
        load_weights(build_model(cfg['model']), cfg['pretrain']['checkpoint'])
    elif cfg['model']['imagenet']:
        load_torchvision_resnet34(build_model(cfg['model']), cfg['model']['imagenet'])


def _kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means of x (N, D) from k random samples -> (k, D) centroids; empty clusters keep theirs."""
    pick = torch.randperm(x.shape[0], generator=generator)[:k].to(x.device)
    centroids = x[pick].clone()
    for _ in range(iters):
        # argmin |x - c|^2 = argmax (x.c - |c|^2 / 2)
        label = (x @ centroids.T - 0.5 * (centroids * centroids).sum(1)).argmax(1)
        sums = torch.zeros_like(centroids).index_add_(0, label, x)
        count = torch.bincount(label, minlength=k).to(x.dtype)
        filled = count > 0
        centroids[filled] = sums[filled] / count[filled, None]
    return centroids


@torch.no_grad()
def init_netvlad_kmeans(model: BEVPlace, images: torch.Tensor, n_descriptors: int = 10000, iters: int = 100,
                        generator: torch.Generator | None = None, batch: int = 16) -> float:
    """NetVLAD init by pytorch-NetVLAD's 'vladv1' recipe, as the official main.py (getClusters) does; returns alpha.

    images: (N, 3, H, W) network inputs (the official code uses 400 random training images). From each image
    ceil(n_descriptors / N) random out1 locations are sampled (unit local features), k-means with
    num_clusters centroids runs for `iters` iterations, alpha = -ln(0.01) / mean(d1 - d2) with d1 > d2 the
    two largest dot products of a feature with the normalised centroids c^_k; then conv.weight = alpha * c^_k
    and centroids = the raw k-means centroids. `generator` (CPU) drives all sampling.
    """
    if images.ndim != 4 or images.shape[0] == 0:
        raise ValueError(f'images must be (N, 3, H, W) with N >= 1, got {tuple(images.shape)}')
    k = model.pooling.num_clusters
    generator = torch.Generator().manual_seed(0) if generator is None else generator
    was_training = model.training
    model.eval()
    per_image = math.ceil(n_descriptors / images.shape[0])
    samples = []
    for start in range(0, images.shape[0], batch):
        out1, _ = model.rem(images[start:start + batch])
        feats = out1.flatten(2).transpose(1, 2)                              # (b, h*w, D)
        take = min(per_image, feats.shape[1])
        # an independent random permutation of the locations per image (argsort of uniforms)
        idx = torch.rand(feats.shape[:2], generator=generator).argsort(dim=1)[:, :take].to(feats.device)
        samples.append(torch.gather(feats, 1, idx[..., None].expand(-1, -1, feats.shape[2])).flatten(0, 1))
    model.train(was_training)
    descs = torch.cat(samples)[:n_descriptors].float()
    if descs.shape[0] < k:
        raise ValueError(f'{descs.shape[0]} local features sampled, fewer than num_clusters={k}')
    centroids = _kmeans(descs, k, iters, generator)
    unit = F.normalize(centroids, dim=1)
    top2 = (descs @ unit.T).topk(2, dim=1).values                           # (M, 2): d1 >= d2
    alpha = -math.log(0.01) / float((top2[:, 0] - top2[:, 1]).mean().clamp_min(1e-12))
    model.pooling.conv.weight.copy_((alpha * unit)[..., None, None])
    model.pooling.centroids.copy_(centroids)
    return alpha
