"""Offline pre-training of BEVPlace++ on the first environment's training sequence (the paper's KITTI 00 step),
or with pretrain.environments=all on every environment's training sequence at once (the joint upper bound).

The BEVPlace++ recipe (official main.py, zjuluolun/BEVPlace2): positives closer than pretrain.pos_radius_m,
negatives farther than pretrain.neg_radius_m; each epoch re-embeds every training frame (randomly rotated)
and takes, per query, one random positive and the pretrain.negatives nearest negatives in descriptor space;
lazy triplet loss; Adam; random rotation of every training image. Model selection: the last epoch (no test
data is used for selection; the per-epoch test F1 is logged for information only).

The logged loss need not fall while the test F1 rises: each epoch re-mines, from the current model, the
hardest negatives among all frames beyond neg_radius_m, so the loss always measures the hardest cases; it
stays near the margin, and `active` (the share of tuples with a non-zero loss) stayed at 1.00 over 8 epochs
of configs/debug.yaml. Progress shows in the test max-F1.

    python train_offline.py                                  # synthetic world, environment 'roads'
    python train_offline.py configs/cpu.yaml                 # the CPU preset
    python train_offline.py --dataset kitti --root /data/kitti            # real KITTI 00
    python train_offline.py configs/cpu.yaml --resume        # continue a killed run (same settings; more
                                                             # pretrain.epochs may follow)
Outputs go to pretrain.run_dir (default runs/pretrain): model.pth (the model to use), checkpoint.pth (resume),
results.json, log.txt, config.yaml, done.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import metrics
from datasets.protocol import (comparable_data, environment_names, load_environments, offline_model_settings,
                               real_roots)
from models.bev import to_network_input
from models.bevplace import (build_model, check_initial_weights, init_netvlad_kmeans, load_torchvision_resnet34,
                             load_weights)
from models.losses import active_share, lazy_triplet_loss
from utils.config import ConfigError, load_config, split_args, stored_config
from utils.io import CheckpointError, atomic_torch_save, atomic_write_json, git_revision, load_checkpoint
from utils.runtime import resolve_device, script_main, start_run
from utils.seed import rng_state, seed_everything, set_rng_state


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=' '.join(__doc__.split('\n\n')[0].split()))  # the first paragraph
    p.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help='delta YAML files (applied in order on configs/default.yaml), then dotted overrides, e.g. pretrain.epochs=4')
    p.add_argument('--dataset', choices=['synthetic', 'kitti'], default=None,
                   help='synthetic: first synthetic environment (default); kitti: real KITTI odometry')
    p.add_argument('--root', default=None, help='KITTI odometry folder holding sequences/ and poses/')
    p.add_argument('--seq', default=None, help="KITTI training sequence (default '00')")
    p.add_argument('--init', default=None, help='start from this checkpoint (ours or official model_best.pth.tar)')
    p.add_argument('--resume', action='store_true', help='continue from <pretrain.run_dir>/checkpoint.pth')
    return p.parse_intermixed_args(argv)


def random_rotate(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Rotate each image (B, C, H, W) by its own random angle in [0, 360) about the centre (bilinear)."""
    theta = torch.rand(x.shape[0], generator=gen) * 2 * math.pi
    c, s = torch.cos(theta), torch.sin(theta)
    zero = torch.zeros_like(c)
    mat = torch.stack([torch.stack([c, -s, zero], 1), torch.stack([s, c, zero], 1)], 1).to(x)
    grid = F.affine_grid(mat, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode='bilinear', padding_mode='zeros', align_corners=False)


@torch.no_grad()
def embed_rotated(model, images: np.ndarray, gen: torch.Generator | None, device, batch: int = 64,
                  channels_last: bool = False) -> np.ndarray:
    """Descriptors (N, D) of uint8 images (N, S, S), each randomly rotated first when gen is given."""
    model.eval()
    out = []
    for s in range(0, len(images), batch):
        x = to_network_input(np.asarray(images[s:s + batch]))
        out.append(model(_device_input(random_rotate(x, gen) if gen is not None else x, device, channels_last))
                   .cpu().numpy())
    return np.concatenate(out)


def _device_input(x: torch.Tensor, device, channels_last: bool) -> torch.Tensor:
    """The (B, 3, S, S) batch on `device`, NHWC when channels_last (oneDNN's fast layout: ~1.5x on CPU)."""
    x = x.to(device)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x


def training_frames(envs: list) -> tuple[np.ndarray, np.ndarray]:
    """Images (N, S, S) uint8 and positions (N, 3) m of the environments' training sequences, one after the
    other. Each environment has its own world frame, so environment k is shifted by k * 1e6 m in x: frames
    of different environments are never positives of each other, and always valid negatives."""
    if len(envs) == 1:
        return envs[0].train.images, envs[0].train.positions
    shift = np.array([1e6, 0.0, 0.0])
    return (np.concatenate([np.asarray(e.train.images) for e in envs]),
            np.concatenate([e.train.positions + k * shift for k, e in enumerate(envs)]))


def mine_tuples(desc: np.ndarray, positions: np.ndarray, pos_r: float, neg_r: float, k: int,
                rng: np.random.Generator, chunk: int = 1024) -> list[tuple[int, int, np.ndarray]]:
    """(query, random positive, k hardest negatives) for every frame that has a positive and k negatives.

    desc (N, D) unit descriptors, positions (N, 3) m. Rows are processed `chunk` at a time so memory stays
    O(chunk * N) for long sequences.
    """
    z, p = torch.from_numpy(desc), torch.from_numpy(positions)
    tuples = []
    for s in range(0, len(p), chunk):
        d_geo = torch.cdist(p[s:s + chunk], p)                        # (c, N) m
        d_feat = torch.cdist(z[s:s + chunk], z)                       # (c, N)
        d_feat[d_geo <= neg_r] = float('inf')                         # only true negatives compete
        n_valid = torch.isfinite(d_feat).sum(1)
        hard = torch.topk(d_feat, min(k, d_feat.shape[1]), dim=1, largest=False).indices.numpy()
        is_pos = (d_geo < pos_r).numpy()
        for r in range(len(is_pos)):
            q = s + r
            is_pos[r, q] = False
            pos = np.flatnonzero(is_pos[r])
            if len(pos) and n_valid[r] >= k:
                tuples.append((q, int(rng.choice(pos)), hard[r]))
    return tuples


def check_resume(cfg: dict, stored: dict | None, ckpt_path: Path, stored_data: dict | None = None) -> None:
    """A ConfigError naming what changed when the checkpoint was trained with other settings that its weights
    depend on (datasets.protocol.offline_model_settings; more epochs, another thread count or device may
    follow); the online settings do not count: runs of every method and seed share one offline model.

    stored_data: the checkpoint's own record of its raw data (offline_model_settings' 'data': world settings
    and generator version, or the data root and loader versions), since the stored config alone cannot show
    that a later commit changed the generator or a loader, nor from which working directory a relative root
    was read; None for checkpoints written before it was recorded."""
    if not isinstance(stored, dict):
        return
    try:
        stored = stored_config(stored, str(ckpt_path))
    except ConfigError as e:
        raise CheckpointError(f'{ckpt_path}: written with settings this repository no longer has ({e}); start '
                              'without --resume') from None

    def comparable(c: dict) -> dict:
        s = offline_model_settings(c)
        s['pretrain'] = {k: v for k, v in s['pretrain'].items() if k != 'epochs'}
        s['numerics'].pop('device')
        return s
    now, then = comparable(cfg), comparable(stored)
    if stored_data is not None:
        then['data'] = comparable_data(stored_data)
    changed = sorted(k if k != 'data' else 'data (its settings, or another data root, world generator or loader '
                     'version)'
                     for k in now if now[k] != then[k])
    if changed:
        raise ConfigError(f'{ckpt_path}: --resume with a different config (changed: {", ".join(changed)}); use '
                          'another pretrain.run_dir or the same settings')


def main(argv=None) -> None:
    args = parse_args(argv)
    files, overrides = split_args(args.args)
    if args.dataset == 'kitti':
        if not args.root:
            raise ConfigError('--dataset kitti needs --root DIR (the folder holding sequences/ and poses/)')
        root = Path(args.root).resolve()
        overrides += ['protocol=real', f'real.data_root={root.parent}', f'real.environments.kitti.path={root.name}',
                      'real.order=[kitti]']
        if args.seq:
            overrides.append(f"real.environments.kitti.train='{args.seq}'")
    origins: dict = {}
    cfg = load_config(files, overrides, origins_out=origins)
    # run_dir alone on the command line is a likely slip: it would be ignored and pretrain.run_dir used
    # (run_ocl.py passes its run's overrides, run_dir among them, with pretrain.run_dir)
    if origins.get('run_dir') == 'command line' and origins.get('pretrain.run_dir') != 'command line':
        raise ConfigError(f"command line: key run_dir is run_ocl.py's run folder; train_offline.py writes to "
                          f"pretrain.run_dir (now {cfg['pretrain']['run_dir']}): set that instead")
    if args.init:
        cfg['pretrain']['checkpoint'] = args.init
    pc = cfg['pretrain']
    # files checked before the run folder and the data exist
    check_initial_weights(cfg)
    if cfg['protocol'] == 'real':
        real_roots(cfg, environment_names(cfg) if pc['environments'] == 'all' else environment_names(cfg)[:1])
    ckpt_path = Path(pc['run_dir']) / 'checkpoint.pth'
    if ckpt_path.is_file() and not args.resume:  # starting over would overwrite a trained or half-trained model
        what = 'a trained model' if (ckpt_path.parent / 'done').is_file() else 'an unfinished training'
        raise ConfigError(f'{pc["run_dir"]} holds {what} ({ckpt_path}): add --resume to continue it (to more '
                          'epochs with a larger pretrain.epochs), or delete the folder (or use another '
                          'pretrain.run_dir) to start over')
    ck = None
    if args.resume and ckpt_path.is_file():
        ck = load_checkpoint(ckpt_path, ('model', 'optimizer', 'rng', 'torch_gen', 'epoch', 'history'))
        check_resume(cfg, ck.get('config'), ckpt_path, ck.get('data'))
    device = resolve_device(cfg)
    data = offline_model_settings(cfg)['data']  # raw data with its generator or loader versions (--resume check)

    # ==== run folder, threads, seed (pretrain.seed: the online seeds of one setting share this model) ====
    cfg['num_threads'] = pc['num_threads'] or cfg['num_threads']
    run_dir = start_run(cfg, 'train_offline.py', pc['run_dir'])
    rng = seed_everything(pc['seed'])
    gen = torch.Generator().manual_seed(pc['seed'])

    # ==== data: the first environment of the protocol, or every one (the joint upper bound) ====
    names = environment_names(cfg)
    envs = load_environments(cfg, names=names if pc['environments'] == 'all' else names[:1])
    images, positions = training_frames(envs)
    for env in envs:
        print(f'environment {env.name}: {len(env.train.images)} training frames {env.train.images.shape[1:]}, '
              f'{len(env.tests)} test sequences')

    # ==== model and optimiser ====
    model = build_model(cfg['model']).to(device)
    if cfg['channels_last']:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=pc['lr'])
    start_epoch, history = 0, []
    if ck is not None:
        model.load_state_dict(ck['model'])
        opt.load_state_dict(ck['optimizer'])
        set_rng_state(rng, ck['rng'])
        gen.set_state(ck['torch_gen'])
        start_epoch = ck['epoch'] + 1
        history = ck['history']
        print(f'resumed from {ckpt_path} after epoch {ck["epoch"]}')
    elif args.resume:
        print(f'no {ckpt_path} yet: training from epoch 0')
    if start_epoch == 0:
        if pc['checkpoint']:
            print(f'init: {load_weights(model, pc["checkpoint"])}')
        else:
            if cfg['model']['imagenet']:
                load_torchvision_resnet34(model, cfg['model']['imagenet'])
            if pc['kmeans_init']:
                pick = rng.choice(len(images), size=min(400, len(images)), replace=False)
                init_netvlad_kmeans(model, to_network_input(np.asarray(images[np.sort(pick)])).to(device),
                                    generator=gen)

    # ==== epochs: re-mine, then one pass over the tuples ====
    for epoch in range(start_epoch, pc['epochs']):
        # descriptors of randomly rotated copies: mining sees the same augmentation as training
        desc = embed_rotated(model, images, gen if pc['rotate_aug'] else None, device,
                             channels_last=cfg['channels_last'])
        tuples = mine_tuples(desc, positions, pc['pos_radius_m'], pc['neg_radius_m'], pc['negatives'], rng)
        order = rng.permutation(len(tuples))
        if pc['max_queries']:
            order = order[:pc['max_queries']]
        model.train()
        losses, active = [], []
        bar = tqdm(range(0, len(order), pc['batch_tuples']), desc=f'epoch {epoch}', unit='step',
                   disable=not cfg['progress'], leave=False)
        for s in bar:
            batch = [tuples[i] for i in order[s:s + pc['batch_tuples']]]
            idx = np.concatenate([[q, p, *n] for q, p, n in batch])  # (B*(2+K),) query, positive, negatives
            x = to_network_input(np.asarray(images[idx]))
            if pc['rotate_aug']:
                x = random_rotate(x, gen)
            z = model(_device_input(x, device, cfg['channels_last'])).view(len(batch), 2 + pc['negatives'], -1)  # (B, 2+K, D)
            loss = lazy_triplet_loss(z[:, 0], z[:, 1], z[:, 2:], margin=pc['margin'])
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            active.append(active_share(z[:, 0], z[:, 1], z[:, 2:], margin=pc['margin']))
            bar.set_postfix(loss=f'{np.mean(losses):.4f}')
        rec = {'epoch': epoch, 'loss': float(np.mean(losses)) if losses else float('nan'),
               'active': float(np.mean(active)) if active else float('nan'), 'tuples': len(tuples)}
        line = f'epoch {epoch:3d}  loss {rec["loss"]:.4f}  active {rec["active"]:.2f}  tuples {len(tuples)}'
        every = pc['eval_every']
        if epoch == pc['epochs'] - 1 or (every and (epoch + 1) % every == 0):
            rows = metrics.evaluate_environments(model, envs, device, cfg['ocl']['eval_batch'],
                                                 channels_last=cfg['channels_last'])
            rec.update(test_max_f1=float(np.mean([r['max_f1'] for r in rows])),
                       test_recall_at_1=float(np.mean([r['recall_at_1'] for r in rows])),
                       test_max_f1_per_env={r['env']: r['max_f1'] for r in rows})
            line += ''.join(f'  {r["env"]} test max-F1 {r["max_f1"]:.3f}' for r in rows)
            if len(rows) == 1:
                line += f'  R@1 {rec["test_recall_at_1"]:.3f}'
        history.append(rec)
        print(line)
        atomic_torch_save(ckpt_path, {'model': model.state_dict(), 'optimizer': opt.state_dict(), 'epoch': epoch,
                                      'config': cfg, 'data': data, 'git': git_revision(), 'rng': rng_state(rng),
                                      'torch_gen': gen.get_state(), 'history': history})

    # ==== records ====
    atomic_torch_save(run_dir / 'model.pth', {'model': model.state_dict(), 'config': cfg, 'git': git_revision(),
                                              'epoch': pc['epochs'] - 1})
    atomic_write_json(run_dir / 'results.json', {'script': 'train_offline.py', 'env': envs[0].name,
                                                 'envs': [e.name for e in envs],
                                                 'epochs': history, 'git': git_revision()})
    (run_dir / 'done').write_text('ok\n')
    print(f'saved {run_dir / "model.pth"}')


if __name__ == '__main__':
    script_main(main)
