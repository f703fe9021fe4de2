"""Training goes on across a restart exactly as without one: a trained mapper written as a
checkpoint file and read into a fresh mapper has the same parameters, Adam moments, step
counts and sampler state, so the next steps give bit-identical parameters."""

from __future__ import annotations

import torch
from qboxroom import render_keyframes

from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig, PriorConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.storage.checkpoint import load_latest_checkpoint, save_checkpoint
from ngm_service.training.config import TrainingConfig


def _mapper() -> Mapper:
    map_cfg = MapConfig(
        encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"),
        prior=PriorConfig(enabled=True, voxel_size_m=0.08),
    )
    train = TrainingConfig(fields_per_step=2, rays_per_field=32, learning_rate=1e-2)
    return Mapper(map_cfg, train, QueryConfig())


def _snapshot(m: Mapper) -> dict[str, torch.Tensor]:
    bank = m.bank
    out = {f"p.{k}": v.clone() for k, v in bank.params.items()}
    for k, (mean, var) in bank.moments.items():
        out[f"m.{k}"], out[f"v.{k}"] = mean.clone(), var.clone()
    out["iterations"] = bank.iterations.clone()
    return out


def test_training_after_a_restart_equals_training_without_one(tmp_path) -> None:
    torch.manual_seed(0)
    a = _mapper()
    for kf in render_keyframes(4, 48, 36):
        a.add_keyframe(kf)
    for _ in range(6):
        a.train_step()
    save_checkpoint(tmp_path, a.state_dict(), wal_position=None, config_hash="x", schema_version=1)
    state, _meta = load_latest_checkpoint(tmp_path)
    b = _mapper()
    b.load_state_dict(state)
    before = _snapshot(a)
    for key, value in _snapshot(b).items():
        assert torch.equal(value, before[key]), key
    moved = [k for k, (mean, _v) in a.bank.moments.items() if mean.abs().sum() > 0]
    assert moved, "the moments were never used: the test would not see them lost"
    for _ in range(3):
        a.train_step()
        b.train_step()
    after_a, after_b = _snapshot(a), _snapshot(b)
    for key, value in after_a.items():
        assert torch.equal(after_b[key], value), key
    assert not torch.equal(after_a["p.table"], before["p.table"])  # the steps changed something
