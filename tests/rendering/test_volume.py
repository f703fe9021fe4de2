"""Occupancy rendering, sphere clipping and the samplers."""

from __future__ import annotations

import torch

from ngm_service.rendering.rays import sphere_segments, stratified, training_samples
from ngm_service.rendering.volume import composite, occupancy, render_weights


def test_occupancy_peaks_at_the_surface() -> None:
    s = torch.tensor([-1.0, -0.1, 0.0, 0.1, 1.0])
    o = occupancy(s, 20.0)
    assert o[2] == 1.0
    assert o[0] < 1e-6 and o[-1] < 1e-6
    torch.testing.assert_close(o[1], o[3])


def test_weights_match_the_product_formula() -> None:
    g = torch.Generator().manual_seed(0)
    s = torch.randn(5, 24, generator=g, dtype=torch.float64)
    w, term = render_weights(s, 20.0)
    o = occupancy(s, 20.0)
    ref = o * torch.cumprod(torch.cat([torch.ones(5, 1, dtype=s.dtype), 1 - o[:, :-1]], 1), 1)
    torch.testing.assert_close(w, ref, atol=1e-8, rtol=1e-6)
    torch.testing.assert_close(term, ref.sum(-1))
    assert (term <= 1 + 1e-9).all()


def test_weights_are_finite_with_an_exact_surface_hit() -> None:
    s = torch.tensor([[1.0, 0.5, 0.0, -0.5, -1.0]], requires_grad=True)
    w, term = render_weights(s, 20.0)
    assert torch.allclose(term, torch.ones(1), atol=1e-4)
    assert w[0, 2] > 0.99
    values = torch.arange(5.0).view(1, 5, 1)
    (composite(w, values).sum() + term.sum()).backward()
    assert torch.isfinite(s.grad).all()


def test_sphere_segments() -> None:
    o = torch.tensor([[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [5.0, 0, 0]])
    d = torch.tensor([[1.0, 0, 0], [0.0, 1, 0], [-1.0, 0, 0], [1.0, 0, 0]])
    c = torch.tensor([3.0, 0, 0])
    near, far, hit = sphere_segments(o, d, c, 1.0)
    assert hit.tolist() == [True, False, False, False]
    torch.testing.assert_close(near[0], torch.tensor(2.0))
    torch.testing.assert_close(far[0], torch.tensor(4.0))
    # A camera inside the sphere starts at 0.
    near, far, hit = sphere_segments(torch.tensor([3.5, 0, 0]), torch.tensor([1.0, 0, 0]), c, 1.0)
    assert bool(hit) and float(near) == 0.0 and abs(float(far) - 0.5) < 1e-6


def test_stratified_one_sample_per_bin() -> None:
    g = torch.Generator().manual_seed(0)
    t = stratified(torch.full((100,), 1.0), torch.full((100,), 3.0), 8, g)
    bins = torch.floor((t - 1.0) / 0.25)
    assert torch.equal(bins, torch.arange(8.0).expand(100, 8))


def test_training_samples_are_depth_guided_and_sorted() -> None:
    g = torch.Generator().manual_seed(0)
    near, far = torch.tensor([1.0, 1.0, 1.0]), torch.tensor([3.0, 3.0, 3.0])
    l_obs = torch.tensor([2.0, 0.0, 5.0])  # in the segment, missing, outside the segment
    lt = training_samples(near, far, l_obs, 8, 16, 0.1, g)
    assert lt.shape == (3, 24)
    assert (lt[:, 1:] >= lt[:, :-1]).all()
    assert ((lt[0] - 2.0).abs() <= 0.1).sum() >= 16
    for i in (1, 2):
        assert ((lt[i] >= 1.0) & (lt[i] <= 3.0)).all()
