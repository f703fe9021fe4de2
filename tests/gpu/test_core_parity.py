"""CPU vs CUDA parity of the field bank, the encodings and a training step (needs CUDA)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.training.bench_step import ArraySource
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def twin_banks(kind: str, compile_mode: str = "off") -> tuple[FieldBank, FieldBank]:
    cfg = MapConfig(encoding=EncodingConfig(kind=kind, compile=compile_mode, init_scale=0.1))
    cpu = FieldBank(cfg, "cpu", seed=0)
    cpu.add_fields(torch.tensor([[0.0, 0, 0], [1.0, 0.5, 0], [0, 2, 1]]), [0, 0, 1])
    gpu = FieldBank(cfg, "cuda", seed=0)
    gpu.load_state_dict(cpu.state_dict())
    return cpu, gpu


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_forward_parity(kind: str) -> None:
    cpu, gpu = twin_banks(kind)
    ids = cpu.alive_ids()
    g = torch.Generator().manual_seed(0)
    p_W = cpu.centers_W()[ids][:, None] + torch.rand(3, 2000, 3, generator=g) - 0.5
    out_cpu = cpu.forward(ids, p_W)
    out_gpu = gpu.forward(ids.cuda(), p_W.cuda()).cpu()
    # Index maths is integer-exact; only the float sums may differ in the last bits.
    torch.testing.assert_close(out_gpu, out_cpu, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("kind", ["permutohedral", "hashgrid"])
def test_index_maths_parity(kind: str) -> None:
    cpu, gpu = twin_banks(kind)
    g = torch.Generator().manual_seed(1)
    u = torch.rand(3, 500, 3, generator=g)
    idx_c, w_c = cpu.encoding.index_maths(u, cpu.shift[:3])
    idx_g, w_g = gpu.encoding.index_maths(u.cuda(), gpu.shift[:3])
    agree = (idx_g.cpu() == idx_c).float().mean()
    assert agree > 0.999  # rounding ties at the finest levels may flip a vertex
    torch.testing.assert_close(w_g.cpu(), w_c, atol=1e-4, rtol=0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_compiled_forward_matches_eager_on_cuda() -> None:
    eager, _ = twin_banks("permutohedral")
    _, compiled = twin_banks("permutohedral", "auto")
    ids = eager.alive_ids()
    p_W = eager.centers_W()[ids][:, None] + torch.rand(3, 1024, 3) - 0.5
    compiled.warm_up(3, 1024)
    out = compiled.infer(ids.cuda(), p_W.cuda()).cpu()
    # on a card the compile must work (the CUDA image has a compiler and Python headers): an
    # eager fallback is a failure here, not a skip
    assert compiled.encoding.compile_active, "torch.compile fell back to eager on CUDA"
    torch.testing.assert_close(out, eager.forward(ids, p_W), atol=1e-4, rtol=1e-4)


def _Source() -> ArraySource:
    """Two analytic keyframes of a wall at z = 3 m (same data on every device)."""
    K = Intrinsics(16.0, 16.0, 15.5, 11.5, 32, 24)
    rgb = np.random.default_rng(0).integers(0, 256, (2, 24, 32, 3), dtype=np.uint8)
    frames = []
    for i in range(2):
        T = np.eye(4)
        T[0, 3] = 0.5 * i
        frames.append(Keyframe(i, float(i), rgb[i], np.full((24, 32), 3.0, np.float32), K, T))
    return ArraySource(frames)


def test_training_step_parity() -> None:
    cfg = MapConfig(encoding=EncodingConfig(compile="off", init_scale=0.1))
    tcfg = TrainingConfig(fields_per_step=2, rays_per_field=64, learning_rate=1e-2)
    banks = []
    for dev in ("cpu", "cuda"):
        bank = FieldBank(cfg, dev, seed=0)
        bank.add_fields(torch.tensor([[0.0, 0, 3.0], [0.5, 0, 3.0]]), [0, 1])
        banks.append(bank)
    trainers = [Trainer(b, cfg, tcfg) for b in banks]
    batch = trainers[0].sample(_Source())
    assert batch is not None and bool(batch.field_valid.all())
    gpu_batch = type(batch)(
        **{k: v.cuda() if torch.is_tensor(v) else v for k, v in vars(batch).items()}
    )
    r_cpu = trainers[0].step_on(batch)
    r_gpu = trainers[1].step_on(gpu_batch)
    assert r_cpu.touched_field_ids == r_gpu.touched_field_ids
    np.testing.assert_allclose(r_gpu.losses["total"], r_cpu.losses["total"], rtol=1e-3)
    for k, v in banks[0].params.items():
        torch.testing.assert_close(banks[1].params[k].cpu(), v, atol=1e-4, rtol=1e-3)
    # A full sampled step runs on CUDA end to end.
    assert trainers[1].step(_Source()).points == 2 * 64 * 24
