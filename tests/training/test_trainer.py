"""Training step on a rendered box room: losses fall, unsampled fields stay bit-identical."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from boxroom import render_keyframes, room_sdf

from ngm_service.core.geometry import backproject_depth
from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.instantiation import instantiate_fields
from ngm_service.storage.keyframes import KeyframeStore
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer, observed_fields

MAP_CFG = MapConfig(encoding=EncodingConfig(compile="off"))


@pytest.fixture(scope="module")
def keyframes():
    return render_keyframes(6)


def build(keyframes, cfg: TrainingConfig, map_cfg: MapConfig = MAP_CFG):
    bank = FieldBank(map_cfg, "cpu", seed=0)
    anchors = Anchors(bank)
    store = KeyframeStore(initial_capacity=2)
    rng = np.random.default_rng(0)
    for kf in keyframes:
        store.add(kf)
        anchors.add_keyframe(kf.keyframe_id, kf.T_W_C, kf.depth_m, kf.intrinsics)
        k = kf.intrinsics
        pts = backproject_depth(
            torch.from_numpy(kf.depth_m),
            torch.tensor([k.fx, k.fy, k.cx, k.cy]),
            torch.from_numpy(kf.T_W_C),
            0.05,
            10.0,
        )
        instantiate_fields(bank, anchors, kf.keyframe_id, pts, rng)
    return bank, store, Trainer(bank, map_cfg, cfg)


def test_steps_lower_the_loss_on_a_fixed_batch(keyframes) -> None:
    cfg = TrainingConfig(fields_per_step=2, rays_per_field=64, learning_rate=1e-2)
    _, store, trainer = build(keyframes, cfg)
    batch = trainer.sample(store)
    assert batch.field_valid.all()
    assert batch.p_W.shape == (2, 64 * 24, 3)
    first = trainer.evaluate(batch)["total"]
    for _ in range(8):
        trainer.step_on(batch)
    assert trainer.evaluate(batch)["total"] < 0.7 * first


def test_step_touches_only_sampled_fields(keyframes) -> None:
    cfg = TrainingConfig(fields_per_step=3, rays_per_field=64)
    bank, store, trainer = build(keyframes, cfg)
    trainer.step(store)  # non-zero moments everywhere that was sampled
    params = {k: v.clone() for k, v in bank.params.items()}
    moments = {k: (m.clone(), v.clone()) for k, (m, v) in bank.moments.items()}
    iters = bank.iterations.clone()
    report = trainer.step(store)
    touched = torch.tensor(report.touched_field_ids)
    assert 0 < touched.numel() <= 3
    assert report.points == 3 * 64 * 24
    assert set(report.losses) == {"color", "depth", "freespace", "tsdf", "total"}
    untouched = torch.ones(bank.capacity, dtype=torch.bool)
    untouched[touched] = False
    for k in params:
        assert torch.equal(bank.params[k][untouched], params[k][untouched]), k
        assert torch.equal(bank.moments[k][0][untouched], moments[k][0][untouched])
        assert torch.equal(bank.moments[k][1][untouched], moments[k][1][untouched])
        assert not torch.equal(bank.params[k][touched], params[k][touched])
    assert torch.equal(bank.iterations[untouched], iters[untouched])
    assert (bank.iterations[touched] == iters[touched] + 1).all()


def test_observed_fields_bias_the_sample(keyframes) -> None:
    cfg = TrainingConfig(fields_per_step=4, rays_per_field=16)
    bank, store, trainer = build(keyframes, cfg)
    kf = keyframes[0]
    obs = observed_fields(
        bank, kf.T_W_C, kf.depth_m, kf.intrinsics, generator=torch.Generator().manual_seed(0)
    )
    assert 0 < obs.numel() < bank.alive_ids().numel()
    batch = trainer.sample(store, obs)
    assert torch.isin(batch.field_ids, obs).sum() >= min(2, obs.numel())


def test_empty_map_and_empty_store() -> None:
    bank = FieldBank(MAP_CFG, "cpu")
    trainer = Trainer(bank, MAP_CFG, TrainingConfig(fields_per_step=2, rays_per_field=8))
    report = trainer.step(KeyframeStore())
    assert report.touched_field_ids == () and report.points == 0


def test_short_run_gives_the_right_sdf_near_the_walls(keyframes) -> None:
    cfg = TrainingConfig(fields_per_step=4, rays_per_field=128, learning_rate=1e-2)
    map_cfg = MapConfig(encoding=EncodingConfig(compile="off", levels=8, finest_scale=1e-2))
    bank, store, trainer = build(keyframes, cfg, map_cfg)
    for _ in range(60):
        trainer.step(store)
    tau = bank.truncation_m
    rng = np.random.default_rng(1)
    p = rng.uniform([0.0, 0.0, 0.0], [4.0, 3.0, 2.5], (40000, 3))
    gt = room_sdf(p)
    keep = (np.abs(gt) < tau) & (np.abs(gt) > 0.3 * tau)
    p, gt = p[keep], gt[keep]
    ids = bank.alive_ids()
    d = torch.cdist(torch.from_numpy(p).float(), bank.centers_W()[ids])
    dist, nearest = d.min(dim=1)
    inside = (dist < bank.radius_m).numpy()
    trained = bank.iterations[ids][nearest].numpy() >= 5
    sdf = np.zeros(len(p))
    with torch.no_grad():
        for j, f in enumerate(ids):
            m = (nearest == j).numpy()
            if m.any():
                out = bank.infer(f[None], torch.from_numpy(p[m]).float()[None])
                sdf[m] = out[0, :, 3].numpy() * tau
    sel = inside & trained
    assert sel.sum() > 200
    sign_ok = np.sign(sdf[sel]) == np.sign(gt[sel])
    assert sign_ok.mean() > 0.9
    assert np.median(np.abs(sdf[sel] - gt[sel])) < tau


def test_batch_is_padded_to_fixed_shapes(keyframes) -> None:
    cfg = TrainingConfig(fields_per_step=4, rays_per_field=32)
    bank, store, trainer = build(keyframes, cfg)
    keep = bank.alive_ids()[:1]
    bank.remove_fields(bank.alive_ids()[1:])
    batch = trainer.sample(store)
    assert batch.l_s.shape == (4, 32, 24) and batch.p_W.shape == (4, 32 * 24, 3)
    assert batch.field_valid.tolist() == [True, False, False, False]
    assert not batch.ray_valid[1:].any()
    report = trainer.step_on(batch)
    assert report.touched_field_ids == (int(keep),)
    assert int(bank.iterations[keep]) == 1


def test_choose_fields_prefers_observed_and_replaces_invisible() -> None:
    from ngm_service.training.sampling import FieldDraw, choose_fields

    cand = torch.tensor([10, 11, 12, 13, 20, 21, 22, 23])  # 4 observed candidates, then others
    draw = FieldDraw(cand, torch.ones(8, dtype=torch.bool), n_observed=4, k_observed=2)
    visible = torch.tensor([False, True, True, True, True, False, True, True])
    slots, valid = choose_fields(draw, visible, 4)
    assert slots.tolist() == [11, 12, 20, 22] and valid.all()
    # Not enough visible non-observed fields: observed ones fill the batch.
    visible = torch.tensor([True, True, True, True, False, False, False, True])
    slots, valid = choose_fields(draw, visible, 4)
    assert slots.tolist() == [10, 11, 12, 23] and valid.all()
    # Too few visible candidates: the rows are filled with invisible ones, marked invalid.
    visible = torch.tensor([False, True, False, False, False, False, False, True])
    slots, valid = choose_fields(draw, visible, 4)
    assert sorted(slots[valid].tolist()) == [11, 23] and len(set(slots.tolist())) == 4


def test_sample_fields_draws_distinct_slots_of_each_group() -> None:
    from ngm_service.training.sampling import sample_fields

    alive = torch.zeros(40, dtype=torch.bool)
    alive[:30] = True
    observed = torch.zeros(40, dtype=torch.bool)
    observed[[1, 5, 7]] = True
    g = torch.Generator().manual_seed(0)
    draw = sample_fields(alive, observed, 3, 8, 0.5, g, oversample=2)
    assert draw.k_observed == 3 and draw.n_observed == 6
    slots = draw.slots.tolist()
    assert len(slots) == 16 and len(set(slots)) == 16
    obs_part, valid = slots[:6], draw.valid.tolist()
    assert sorted(s for s, ok in zip(obs_part, valid[:6], strict=True) if ok) == [1, 5, 7]
    assert all(valid[6:]) and all(alive[s] for s in slots[6:])
    few = sample_fields(alive & (torch.arange(40) < 5), None, 0, 8, 0.5, g, oversample=2)
    assert few.valid.sum() == 5 and len(set(few.slots.tolist())) == 16


def test_restore_across_devices_reseeds_a_foreign_generator_state(keyframes, caplog) -> None:
    """A map written on CPU (5,056-byte generator state) restores on CUDA (16 bytes), and
    back: ``set_state`` of the other layout raises, the sampler reseeds with a warning."""
    cfg = TrainingConfig(fields_per_step=2, rays_per_field=64)
    _, store, trainer = build(keyframes, cfg)
    trainer.step(store)
    saved = trainer.state_dict()
    cuda_layout = {**saved, "generator": torch.zeros(16, dtype=torch.uint8)}  # 16-byte state
    with caplog.at_level("WARNING", logger="ngm_service.training.trainer"):
        trainer.load_state_dict(cuda_layout)
    assert trainer.steps == saved["steps"]
    assert any("another device layout" in r.getMessage() for r in caplog.records)
    again = build(keyframes, cfg)[2]
    again.load_state_dict(cuda_layout)  # the same reseed: runs stay reproducible
    assert torch.equal(trainer.generator.get_state(), again.generator.get_state())
    trainer.load_state_dict(saved)  # its own layout still restores exactly
    assert torch.equal(trainer.generator.get_state(), saved["generator"])
