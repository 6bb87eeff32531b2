"""The official BEVPlace++ forward, kept as the test reference of models/bevplace.py's batched forward.

`official_forward` re-implements `REIN.py` of the official code (zjuluolun/BEVPlace2) as released: a Python
loop over the rotations (warp + trunk + back-rotation per rotation, float32 angles from torch.arange), the
dense `out2` always computed, NetVLAD residuals accumulated in a loop over clusters. It runs on a BEVPlace
module's own submodules, so both forwards share weights. tests/test_bevplace.py checks that they agree and
benchmarks/descriptor.py times one against the other.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from models.bevplace import BEVPlace, NetVLAD


def _official_netvlad(pool: NetVLAD, x: torch.Tensor) -> torch.Tensor:
    n, c = x.shape[:2]
    soft_assign = F.softmax(pool.conv(x).view(n, pool.num_clusters, -1), dim=1)
    x_flatten = x.view(n, c, -1)
    vlad = torch.zeros(n, pool.num_clusters, c, dtype=x.dtype, device=x.device)
    for k in range(pool.num_clusters):
        residual = x_flatten.unsqueeze(0).permute(1, 0, 2, 3) - \
            pool.centroids[k:k + 1, :].expand(x_flatten.size(-1), -1, -1).permute(1, 2, 0).unsqueeze(0)
        residual = residual * soft_assign[:, k:k + 1, :].unsqueeze(2)
        vlad[:, k:k + 1, :] = residual.sum(dim=-1)
    vlad = F.normalize(vlad, p=2, dim=2)
    return F.normalize(vlad.view(n, -1), p=2, dim=1)


def _official_affine(angle: torch.Tensor, batch: int, ref: torch.Tensor) -> torch.Tensor:
    aff = torch.zeros(batch, 2, 3, device=ref.device, dtype=ref.dtype)
    aff[:, 0, 0] = torch.cos(angle)
    aff[:, 0, 1] = torch.sin(angle)
    aff[:, 1, 0] = -torch.sin(angle)
    aff[:, 1, 1] = torch.cos(angle)
    return aff


def official_forward(model: BEVPlace, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(out1, out2, global descriptor) exactly as the official REIN forward computes them."""
    rem = model.rem
    b, _, h, w = x.shape
    angles = (-torch.arange(0, 359.00001, 360.0 / rem.rotations) / 180 * math.pi).to(x.device)
    equ_features = []
    for angle in angles:
        grid = F.affine_grid(_official_affine(-angle, b, x), x.size(), align_corners=True).type_as(x)
        out = rem.encoder(F.grid_sample(x, grid, align_corners=True, mode='bicubic'))
        if not equ_features:
            feat_size = out.size()
        grid = F.affine_grid(_official_affine(angle, b, x), feat_size, align_corners=True).type_as(x)
        equ_features.append(F.grid_sample(out, grid, align_corners=True, mode='bicubic').unsqueeze(-1))
    equ = torch.max(torch.cat(equ_features, dim=-1), dim=-1)[0]
    aff = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], device=x.device, dtype=x.dtype).unsqueeze(0).repeat(b, 1, 1)
    c = equ.shape[1]
    out1 = F.grid_sample(equ, F.affine_grid(aff, torch.Size((b, c, h // 4, w // 4)), align_corners=True),
                         align_corners=True, mode='bicubic')
    out2 = F.grid_sample(equ, F.affine_grid(aff, torch.Size((b, c, h, w)), align_corners=True),
                         align_corners=True, mode='bicubic')
    out1, out2 = F.normalize(out1, dim=1), F.normalize(out2, dim=1)
    return out1, out2, _official_netvlad(model.pooling, out1)
