"""BEVPlace++ network: official state-dict layout, checkpoint loading, agreement with the official forward,
rotation invariance of the REM descriptor, k-means NetVLAD init."""
import numpy as np
import pytest
import torch

from models.bev import density_image, to_network_input
from models.bevplace import (PRESETS, BEVPlace, CheckpointError, build_model, embed_images, init_netvlad_kmeans,
                             _resample, _rotate, _rotations, load_torchvision_resnet34, load_weights)
from tests.reference_bevplace import official_forward
from tests.scans import hdl64_like_scan

BN = ('weight', 'bias', 'running_mean', 'running_var', 'num_batches_tracked')


@pytest.fixture(autouse=True)
def one_thread():
    """These convolutions are small: on a shared 2-core machine OpenMP barriers between 2 threads make them
    up to 40x slower than 1 thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def bn(prefix, c):
    return {f'{prefix}.{k}': (() if k == 'num_batches_tracked' else (c,)) for k in BN}


def official_keys():
    """The official REIN state dict: torchvision resnet34 children[:-4] as rem.encoder.<0..5>, NetVLAD as pooling."""
    keys = {'rem.encoder.0.weight': (64, 3, 7, 7), **bn('rem.encoder.1', 64)}
    for b in range(3):
        keys.update({f'rem.encoder.4.{b}.conv{i}.weight': (64, 64, 3, 3) for i in (1, 2)})
        keys.update({**bn(f'rem.encoder.4.{b}.bn1', 64), **bn(f'rem.encoder.4.{b}.bn2', 64)})
    keys['rem.encoder.5.0.conv1.weight'] = (128, 64, 3, 3)
    keys.update({f'rem.encoder.5.{b}.conv1.weight': (128, 128, 3, 3) for b in (1, 2, 3)})
    keys.update({f'rem.encoder.5.{b}.conv2.weight': (128, 128, 3, 3) for b in range(4)})
    for b in range(4):
        keys.update({**bn(f'rem.encoder.5.{b}.bn1', 128), **bn(f'rem.encoder.5.{b}.bn2', 128)})
    keys['rem.encoder.5.0.downsample.0.weight'] = (128, 64, 1, 1)
    keys.update(bn('rem.encoder.5.0.downsample.1', 128))
    keys.update({'pooling.centroids': (64, 128), 'pooling.conv.weight': (64, 128, 1, 1)})
    return keys


def gen(seed):
    return torch.Generator().manual_seed(seed)


def bev_batch(n, seed, pixel_m):
    rng = np.random.default_rng(seed)
    return np.stack([density_image(hdl64_like_scan(20000, rng), pixel_m=pixel_m) for _ in range(n)])


def test_state_dict_is_the_official_98_keys():
    expected = official_keys()
    assert len(expected) == 98
    state = BEVPlace().state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == expected
    assert sum(p.numel() for p in BEVPlace().parameters()) == 1_364_288  # analytic: trunk 1 347 904 + NetVLAD 16 384


def test_construction_is_seeded_and_leaves_global_rng_alone():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a, b = BEVPlace(**PRESETS['cpu'], generator=gen(5)), BEVPlace(**PRESETS['cpu'], generator=gen(5))
    assert torch.equal(torch.get_rng_state(), before)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    c = BEVPlace(**PRESETS['cpu'], generator=gen(6))
    assert not torch.equal(a.rem.encoder[0].weight, c.rem.encoder[0].weight)


def test_fast_forward_matches_official_forward():
    model = BEVPlace(**PRESETS['cpu'], generator=gen(0)).eval()
    x = to_network_input(bev_batch(2, 0, pixel_m=1.25))
    with torch.no_grad():
        out1, out2, desc = model(x, dense=True)
        ref1, ref2, ref = official_forward(model, x)
        fast = model(x)
    assert out1.shape == (2, 32, 16, 16) and out2.shape == (2, 32, 65, 65) and desc.shape == (2, 512)
    torch.testing.assert_close(out1, ref1, atol=1e-5, rtol=0)
    torch.testing.assert_close(out2, ref2, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast, ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(fast.norm(dim=1), torch.ones(2))
    with torch.no_grad():  # affine matrices follow the input dtype
        torch.testing.assert_close(model.double()(x[:1].double()).float(), fast[:1], atol=1e-5, rtol=0)


@pytest.mark.parametrize('rotations', [4, 8])
@pytest.mark.parametrize('inverse', [False, True])
def test_quarter_turn_warps_are_the_grid_sample_warps_bit_for_bit(rotations, inverse):
    # REM warps multiples of 90 deg with torch.rot90; grid_sample at those angles samples pixel centres only
    x = torch.rand(rotations * 2, 3, 9, 9, generator=gen(4))
    angles = tuple(-i * 360.0 / rotations for i in range(rotations))
    ref = _resample(x, _rotations(angles, 2, inverse, x), (9, 9))
    assert torch.equal(_rotate(x, angles, inverse), ref)


def test_embed_images_batches_in_eval_mode_and_restores_the_mode():
    model = build_model(PRESETS['cpu']).train()
    assert model.descriptor_dim == 512
    images = bev_batch(3, 5, pixel_m=1.25)
    desc = embed_images(model, images, torch.device('cpu'), batch=2)
    assert model.training and desc.shape == (3, 512) and desc.dtype == np.float32
    with torch.no_grad():
        ref = model.eval()(to_network_input(images)).numpy()
    np.testing.assert_allclose(desc, ref, atol=1e-5, rtol=0)
    assert embed_images(model, images[:0], torch.device('cpu')).shape == (0, 512)


def test_channels_last_gives_the_same_descriptor():
    model = BEVPlace(**PRESETS['cpu'], generator=gen(0)).eval()
    x = to_network_input(bev_batch(2, 0, pixel_m=1.25))
    with torch.no_grad():
        ref = model(x)
        model.to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)
        desc = model(x_cl)
    assert not x_cl.is_contiguous()  # the input really is NHWC, so REM's channels_last branch ran
    torch.testing.assert_close(desc, ref, atol=1e-5, rtol=0)


def test_rot90_of_the_bev_leaves_the_descriptor_unchanged():
    # Paper geometry and rotations (201 x 201, 8 x 45 deg), narrower trunk to keep the test fast. Random
    # NetVLAD weights map every input to nearly the same descriptor, so k-means init makes them discriminative.
    images = bev_batch(3, 1, pixel_m=0.4)
    x = to_network_input(images)
    rotated = to_network_input(np.rot90(images, axes=(1, 2)).copy())
    model = BEVPlace(rotations=8, width=16, num_clusters=16, generator=gen(1))
    init_netvlad_kmeans(model, x[1:], n_descriptors=500, iters=20, generator=gen(2))
    with torch.no_grad():
        d, d_rot = model.eval()(x[:2]), model(rotated[:1])
    assert float(d[0] @ d_rot[0]) >= 0.95
    assert float(d[0] @ d[1]) < 0.9  # another scene is far: the check above can fail


def test_without_rem_rot90_changes_the_descriptor():
    images = bev_batch(3, 2, pixel_m=1.25)
    x = to_network_input(images)
    model = BEVPlace(**{**PRESETS['cpu'], 'rotations': 1}, generator=gen(1))
    init_netvlad_kmeans(model, x[1:], n_descriptors=500, iters=20, generator=gen(2))
    with torch.no_grad():
        d = model.eval()(x[:1])
        d_rot = model(to_network_input(np.rot90(images[:1], axes=(1, 2)).copy()))
    assert float(d[0] @ d_rot[0]) < 0.95


def test_train_mode_gradients_are_finite():
    model = BEVPlace(**PRESETS['cpu'], generator=gen(0)).train()
    model(to_network_input(bev_batch(2, 3, pixel_m=1.25))).sum().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert model.rem.encoder[1].momentum == pytest.approx(1 - 0.9 ** 4)  # one pass stands for 4 official ones


@pytest.mark.parametrize('fmt', ['official', 'state_dict', 'repo'])
def test_load_weights_round_trip(tmp_path, fmt):
    src = BEVPlace(**PRESETS['cpu'], generator=gen(1))
    state = src.state_dict()
    payload = {'official': {'state_dict': {f'module.{k}': v for k, v in state.items()}, 'epoch': 5,
                            'optimizer': {'state': {}, 'param_groups': []}},
               'state_dict': state,
               'repo': {'model': state, 'step': 40, 'config': {'model': PRESETS['cpu']}}}[fmt]
    path = tmp_path / 'w.pth'
    torch.save(payload, path)
    dst = BEVPlace(**PRESETS['cpu'], generator=gen(2))
    summary = load_weights(dst, path)
    assert summary['format'] == fmt and summary['tensors'] == len(state)
    assert summary.get('epoch', 5) == 5 and summary.get('step', 40) == 40 and 'config' not in summary
    assert all(torch.equal(v, dst.state_dict()[k]) for k, v in state.items())


def test_load_weights_mismatch_names_the_file(tmp_path):
    path = tmp_path / 'narrow.pth'
    torch.save({'model': BEVPlace(**PRESETS['cpu']).state_dict()}, path)
    with pytest.raises(CheckpointError, match=r'narrow\.pth.*82 shape mismatches.*\(16, 32\) vs \(64, 128\)'):
        load_weights(BEVPlace(), path)
    partial = tmp_path / 'partial.pth'
    state = BEVPlace(**PRESETS['cpu']).state_dict()
    state.pop('pooling.centroids')
    state['extra.weight'] = torch.zeros(1)
    torch.save(state, partial)
    with pytest.raises(CheckpointError, match=r'partial\.pth.*1 missing.*pooling\.centroids.*1 unexpected'):
        load_weights(BEVPlace(**PRESETS['cpu']), partial)
    garbage = tmp_path / 'garbage.pth'
    garbage.write_bytes(b'not a checkpoint')
    with pytest.raises(CheckpointError, match=r'garbage\.pth'):
        load_weights(BEVPlace(**PRESETS['cpu']), garbage)


def torchvision_resnet34_state(with_counters=True):
    """Key names and shapes of torchvision's resnet34().state_dict(), random values."""
    shapes = {'conv1.weight': (64, 3, 7, 7), **bn('bn1', 64)}
    c_in = 64
    for layer, (blocks, c) in enumerate([(3, 64), (4, 128), (6, 256), (3, 512)], start=1):
        for b in range(blocks):
            p = f'layer{layer}.{b}'
            shapes.update({f'{p}.conv1.weight': (c, c_in if b == 0 else c, 3, 3), **bn(f'{p}.bn1', c),
                           f'{p}.conv2.weight': (c, c, 3, 3), **bn(f'{p}.bn2', c)})
            if b == 0 and c != c_in:
                shapes.update({f'{p}.downsample.0.weight': (c, c_in, 1, 1), **bn(f'{p}.downsample.1', c)})
        c_in = c
    shapes.update({'fc.weight': (1000, 512), 'fc.bias': (1000,)})
    g = gen(7)
    return {k: torch.randint(0, 100, s, generator=g) if k.endswith('num_batches_tracked') else torch.rand(s, generator=g)
            for k, s in shapes.items() if with_counters or not k.endswith('num_batches_tracked')}


@pytest.mark.parametrize('with_counters', [True, False])
def test_torchvision_resnet34_loads_into_the_trunk(tmp_path, with_counters):
    state = torchvision_resnet34_state(with_counters)
    path = tmp_path / 'resnet34.pth'
    torch.save(state, path)
    model = BEVPlace(generator=gen(0))
    netvlad = model.pooling.conv.weight.clone()
    load_torchvision_resnet34(model, path)
    enc = model.rem.encoder
    assert torch.equal(enc[0].weight, state['conv1.weight'])
    assert torch.equal(enc[1].running_var, state['bn1.running_var'])
    assert torch.equal(enc[4][2].conv2.weight, state['layer1.2.conv2.weight'])
    assert torch.equal(enc[5][0].downsample[1].bias, state['layer2.0.downsample.1.bias'])
    assert torch.equal(enc[5][3].bn2.weight, state['layer2.3.bn2.weight'])
    assert int(enc[5][3].bn2.num_batches_tracked) == (int(state['layer2.3.bn2.num_batches_tracked'])
                                                     if with_counters else 0)
    assert torch.equal(model.pooling.conv.weight, netvlad)
    with pytest.raises(CheckpointError, match=r'resnet34\.pth.*width 16'):
        load_torchvision_resnet34(BEVPlace(**PRESETS['cpu']), path)


def test_kmeans_init_gives_sharp_assignments():
    x = to_network_input(bev_batch(4, 4, pixel_m=1.25))
    model = BEVPlace(**PRESETS['cpu'], generator=gen(0))
    with torch.no_grad():
        out1, _ = model.eval().rem(x)
        before = torch.softmax(model.pooling.conv(out1).flatten(2), 1).max(1).values.median()
    model.train()
    alpha = init_netvlad_kmeans(model, x, n_descriptors=800, iters=30, generator=gen(3))
    assert model.training  # mode restored
    assert alpha > 0 and all(torch.isfinite(p).all() for p in model.pooling.parameters())
    unit = torch.nn.functional.normalize(model.pooling.centroids, dim=1)
    torch.testing.assert_close(model.pooling.conv.weight[:, :, 0, 0], alpha * unit)
    with torch.no_grad():
        after = torch.softmax(model.pooling.conv(out1).flatten(2), 1).max(1).values.median()
    assert before < 0.2 < 0.9 < after  # from near-uniform over 16 clusters to one dominant cluster
    again = BEVPlace(**PRESETS['cpu'], generator=gen(0))
    init_netvlad_kmeans(again, x, n_descriptors=800, iters=30, generator=gen(3))
    assert torch.equal(again.pooling.centroids, model.pooling.centroids)
