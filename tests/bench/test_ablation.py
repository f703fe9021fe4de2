"""``ngm-bench ablation``: a lever really is off in its variant, records are tagged and kept
apart from ``live``, and the report draws them."""

from __future__ import annotations

import contextlib
import io
import json

import pytest
from test_live import RATE, SCENE, TINY

from ngm_service.bench import ablation
from ngm_service.bench.baselines.results import load_results
from ngm_service.bench.cli import main
from ngm_service.bench.report_ablation import section_ablation
from ngm_service.config import deep_merge, load_settings


def test_keyframe_variant_streams_without_view_change_keyframes(tmp_path, monkeypatch) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    results = tmp_path / "results"
    monkeypatch.setenv("NGM_CACHE_DIR", str(tmp_path / "cache"))
    argv = ["ablation", "--scene", SCENE, "--rate", str(RATE), "--settle-s", "1"]
    argv += ["--variants", "no view-change keyframes", "--config", str(cfg)]
    argv += ["--samples", "20000", "--json", "--quiet", "--results-dir", str(results)]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(argv) == 0
    rec = json.loads(out.getvalue().strip().splitlines()[-1])
    assert rec["ablation"] == "no view-change keyframes" and rec["scene"] == SCENE
    # 40 frames, a keyframe every 10th and no other (with the lever on: 30 keyframes)
    assert rec["keyframes"] == 4 and rec["keyframe_trans_m"] is None
    assert 0.0 <= rec["end_f1_5cm"] <= 1.0 and rec["fields"] > 0
    stored = load_results(results)
    assert [r["ablation"] for r in stored["ablation"]] == ["no view-change keyframes"]
    assert "live" not in stored  # the live table shows the product, not its ablations
    img = tmp_path / "img"
    text = "\n".join(section_ablation(stored, img, "img"))
    assert "| no view-change keyframes |" in text and "Not run yet" not in text
    assert (img / "ablation_f1_vs_s.png").stat().st_size > 1000


def test_variant_settings_reach_the_service_settings(tmp_path) -> None:
    base = tmp_path / "base.yaml"
    base.write_text("map:\n  encoding: {levels: 4}\n  prior: {voxel_size_m: 0.04}\n")
    path = ablation.variant_config("no prior", base, tmp_path)
    settings = load_settings("cpu", config_file=path)
    assert settings.map.prior.enabled is False  # the lever is off
    assert settings.map.encoding.levels == 4 and settings.map.prior.voxel_size_m == 0.04
    assert load_settings("cpu").map.prior.enabled is True  # and on in the profile
    stride = ablation.variant_config("fields planned from every pixel", None, tmp_path)
    assert load_settings("cpu", config_file=stride).map.instantiation_stride == 1
    assert load_settings("cpu").map.instantiation_stride == 4
    assert ablation.variant_config("all levers", base, tmp_path) == base


def test_variants_and_merged_settings() -> None:
    assert ablation.pick_variants(None) == list(ablation.VARIANTS)
    assert ablation.pick_variants("no prior, all levers") == ["no prior", "all levers"]
    with pytest.raises(ValueError, match="unknown"):
        ablation.pick_variants("no prior,faster")
    base = {"map": {"encoding": {"levels": 4}, "prior": {"voxel_size_m": 0.04}}, "x": 1}
    got = deep_merge(base, {"map": {"prior": {"enabled": False}}})
    assert got == {
        "map": {"encoding": {"levels": 4}, "prior": {"voxel_size_m": 0.04, "enabled": False}},
        "x": 1,
    }
    assert base["map"]["prior"] == {"voxel_size_m": 0.04}  # not mutated
