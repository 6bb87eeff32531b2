"""The CUDA path (skipped without a CUDA device; `make test` stays CPU-only and green).

On a GPU machine: `python -m pytest tests/test_cuda.py` (also part of `make bench-gpu`). Checks: BEVPlace++
forward and backward on CUDA equal the CPU's within 1e-4 in fp32; bf16 autocast descriptors within cosine
0.999 of fp32; one observe() step of every method on CUDA; a method state saved on CUDA resumes on the CPU
and the reverse, making the same next step; nothing in the memories or the stream state is a device tensor.
"""
import numpy as np
import pytest
import torch

from methods import METHODS
from models.bevplace import BEVPlace
from tests.test_methods import after_first_env, flat_params, loop_frames, make_method
from utils.io import atomic_torch_save, torch_load

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason='needs a CUDA device')]
CUDA = torch.device('cuda')


def on(method, device: torch.device):
    """The method's network and optimiser state moved to `device` (what run_ocl.py's device setting does)."""
    method.model.to(device)
    method.device = device
    for state in method.opt.state.values():
        for k, v in state.items():
            if torch.is_tensor(v) and v.dim() > 0:
                state[k] = v.to(device)
    return method


def test_forward_and_backward_on_cuda_equal_the_cpu_in_fp32():
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    cpu = BEVPlace(rotations=8, width=16, num_clusters=16, generator=torch.Generator().manual_seed(0))
    gpu = BEVPlace(rotations=8, width=16, num_clusters=16).to(CUDA)
    gpu.load_state_dict(cpu.state_dict())
    x = torch.rand(4, 3, 65, 65, generator=torch.Generator().manual_seed(1))
    out_cpu, out_gpu = cpu(x), gpu(x.to(CUDA))
    assert torch.allclose(out_gpu.cpu(), out_cpu, atol=1e-4)
    out_cpu.pow(2).sum().backward()
    out_gpu.pow(2).sum().backward()
    for (name, p), q in zip(cpu.named_parameters(), gpu.parameters()):
        assert torch.allclose(q.grad.cpu(), p.grad, atol=1e-4, rtol=1e-3), name


def test_bf16_autocast_descriptors_are_within_cosine_0999_of_fp32():
    model = BEVPlace(rotations=8, width=64, num_clusters=64, generator=torch.Generator().manual_seed(0)).to(CUDA).eval()
    x = torch.rand(8, 3, 201, 201, generator=torch.Generator().manual_seed(2)).to(CUDA)
    with torch.no_grad():
        ref = model(x)
        with torch.autocast('cuda', dtype=torch.bfloat16):
            low = model(x).float()
    assert float(torch.nn.functional.cosine_similarity(low, ref, dim=1).min()) >= 0.999


@pytest.mark.parametrize('name', [n for n, cls in METHODS.items() if cls.trains])
def test_one_observe_step_of_every_method_on_cuda_and_no_device_tensor_in_the_memories(name):
    m = on(make_method(name), CUDA)
    m.begin_env(1)
    logs = [m.observe([f]) for f in loop_frames(1, 10, seed=0)]
    assert any('triplet' in log for log in logs)
    sd = m.state_dict()

    def device_tensors(tree, path=''):
        if isinstance(tree, dict):
            return [p for k, v in tree.items() for p in device_tensors(v, f'{path}.{k}')]
        if isinstance(tree, (list, tuple)):
            return [p for i, v in enumerate(tree) for p in device_tensors(v, f'{path}[{i}]')]
        return [path] if torch.is_tensor(tree) and tree.is_cuda else []
    # only the network, the optimiser and method tensors (teacher, Fisher) live on the device
    assert [p for p in device_tensors({k: v for k, v in sd.items() if k not in ('model', 'optimizer', 'extra')})] == []
    assert isinstance(m.stm.items.desc, np.ndarray)


@pytest.mark.parametrize('name', ['er', 'oclplace', 'ewcpp', 'incloud'])
@pytest.mark.parametrize('saved_on, resumed_on', [('cuda', 'cpu'), ('cpu', 'cuda')])
def test_a_state_saved_on_one_device_resumes_on_the_other(name, saved_on, resumed_on, tmp_path):
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    a = on(after_first_env(name, n2=4), torch.device(saved_on))
    atomic_torch_save(tmp_path / 'ckpt.pth', a.state_dict())
    b = on(make_method(name, seed=7), torch.device(resumed_on))
    b.load_state_dict(torch_load(tmp_path / 'ckpt.pth'))  # loaded onto the CPU, as run_ocl.py does
    b.rng.bit_generator.state = a.rng.bit_generator.state
    frame = loop_frames(2, 1, seed=0, start=4)
    a.observe(frame)
    b.observe(frame)
    assert torch.allclose(flat_params(a.model).cpu(), flat_params(b.model).cpu(), atol=1e-4)
