"""Settings: profiles, YAML files, environment, validation errors."""

from __future__ import annotations

import pytest

from ngm_service.config import SettingsError, available_profiles, load_settings, settings_as_yaml


def test_profiles_ship_cpu_and_paper() -> None:
    assert {"cpu", "paper"} <= set(available_profiles())


def test_paper_profile_has_paper_values() -> None:
    s = load_settings("paper")
    assert s.map.field_radius_m == 1.0
    assert s.map.truncation_m == 0.1
    assert s.map.geometry_factor == 20.0
    assert s.map.encoding.levels == 16
    assert s.map.encoding.features_per_level == 2
    assert s.map.encoding.log2_table_size == 12
    t = s.training
    assert (t.iterations_per_frame, t.fields_per_step, t.rays_per_field) == (5, 32, 512)
    assert (t.uniform_samples, t.depth_samples) == (8, 16)
    assert (t.freespace_weight, t.tsdf_weight) == (40.0, 50.0)
    assert (t.learning_rate, t.weight_decay) == (1e-3, 1e-5)
    assert (s.queries.knn, s.queries.distance_factor) == (2, 10.0)


def test_yaml_file_overrides_profile(tmp_path) -> None:
    f = tmp_path / "ngm.yaml"
    f.write_text("training:\n  rays_per_field: 64\nmap:\n  truncation_m: 0.2\n")
    s = load_settings("paper", f)
    assert s.training.rays_per_field == 64
    assert s.map.truncation_m == 0.2
    assert s.training.fields_per_step == 32  # untouched keys keep the profile's value


def test_env_overrides_file(tmp_path, monkeypatch) -> None:
    f = tmp_path / "ngm.yaml"
    f.write_text("training:\n  rays_per_field: 64\n")
    monkeypatch.setenv("NGM_TRAINING__RAYS_PER_FIELD", "128")
    monkeypatch.setenv("NGM_DEVICE", "cpu")
    s = load_settings("paper", f)
    assert s.training.rays_per_field == 128
    assert s.device == "cpu"


def test_invalid_value_names_the_field(tmp_path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("training:\n  fields_per_step: 0\n")
    with pytest.raises(SettingsError, match=r"training\.fields_per_step"):
        load_settings("cpu", f)


def test_unknown_key_is_rejected(tmp_path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("map:\n  radius: 2\n")
    with pytest.raises(SettingsError, match=r"map\.radius"):
        load_settings("cpu", f)


def test_unknown_profile_lists_the_available_ones() -> None:
    with pytest.raises(SettingsError, match="available"):
        load_settings("no-such-profile")


def test_non_mapping_yaml_is_rejected(tmp_path) -> None:
    f = tmp_path / "list.yaml"
    f.write_text("- 1\n- 2\n")
    with pytest.raises(SettingsError, match="mapping"):
        load_settings("cpu", f)


def test_dump_is_yaml_that_loads_back(tmp_path) -> None:
    s = load_settings("paper")
    f = tmp_path / "dump.yaml"
    f.write_text(settings_as_yaml(s))
    assert load_settings("paper", f) == s
