"""The compiled losses equal the eager ones, values and gradients, and fall back cleanly."""

from __future__ import annotations

import pytest
import torch

from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.training.bench_step import box_room_keyframes, build_map
from ngm_service.training.config import TrainingConfig
from ngm_service.training.losses import (
    batch_tensors,
    compiled_loss_vector,
    loss_constants,
    loss_vector,
)
from ngm_service.training.trainer import Trainer


def _batch_and_output():
    map_cfg = MapConfig(encoding=EncodingConfig(compile="off", levels=4))
    cfg = TrainingConfig(fields_per_step=2, rays_per_field=32)
    bank, _, store = build_map(map_cfg, box_room_keyframes(4, 32, 24), "cpu")
    batch = Trainer(bank, map_cfg, cfg).sample(store)
    B, R, S = batch.l_s.shape
    with torch.no_grad():
        out = bank.forward(batch.field_ids, batch.p_W).reshape(B, R, S, 4)
    return out, batch, loss_constants(cfg, bank.truncation_m, map_cfg.geometry_factor)


def _value_and_grad(fn, out, tensors):
    x = out.clone().requires_grad_()
    vec = fn(x, tensors)
    vec[-1].backward()
    return vec.detach(), x.grad


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile itself
def test_compiled_losses_equal_eager() -> None:
    out, batch, kw = _batch_and_output()
    tensors = batch_tensors(batch)
    compiled = compiled_loss_vector(kw, enabled=True, background=False)
    got = _value_and_grad(lambda o, t: compiled(o, *t), out, tensors)
    if not compiled.active:
        pytest.skip("torch.compile is unavailable here; the eager fallback was used")
    want = _value_and_grad(lambda o, t: loss_vector(o, *t, **kw), out, tensors)
    torch.testing.assert_close(got[0], want[0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(got[1], want[1], atol=1e-7, rtol=1e-4)


def test_disabled_runs_eager() -> None:
    out, batch, kw = _batch_and_output()
    tensors = batch_tensors(batch)
    off = compiled_loss_vector(kw, enabled=False)
    torch.testing.assert_close(off(out, *tensors), loss_vector(out, *tensors, **kw))
    assert torch.isfinite(off(out, *tensors)).all()
