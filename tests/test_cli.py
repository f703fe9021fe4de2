"""The ngm-service command line: help, check, dump-config."""

from __future__ import annotations

import json
import subprocess
import sys

import yaml

from ngm_service.cli import main


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "ngm_service", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_help_lists_every_command() -> None:
    out = _run("--help")
    assert out.returncode == 0
    for cmd in ("serve", "demo", "status", "dump-config", "check"):
        assert cmd in out.stdout


def test_check_reports_versions_and_device(capsys) -> None:
    assert main(["check", "--json", "--device", "cpu"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["device"] == "cpu"
    assert report["torch"] and report["zenoh"] != "unknown"
    assert isinstance(report["cuda_usable"], bool)


def test_check_cuda_without_cuda_fails_clearly(capsys) -> None:
    import torch

    code = main(["check", "--json", "--device", "cuda"])
    report = json.loads(capsys.readouterr().out)
    if torch.cuda.is_available():
        assert code == 0 and report["device"] == "cuda"
    else:
        assert code == 1 and report["device"].startswith("unavailable")


def test_dump_config_paper_prints_paper_values() -> None:
    out = _run("dump-config", "--profile", "paper")
    assert out.returncode == 0, out.stderr
    data = yaml.safe_load(out.stdout)
    assert data["profile"] == "paper"
    assert data["training"]["fields_per_step"] == 32
    assert data["training"]["rays_per_field"] == 512
    assert data["map"]["encoding"]["log2_table_size"] == 12


def test_invalid_settings_fail_at_start_with_a_clear_message(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("training:\n  learning_rate: -1\n")
    out = _run("dump-config", "--config", str(bad))
    assert out.returncode == 2
    assert "training.learning_rate" in out.stderr


def test_console_scripts_exist() -> None:
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="console_scripts")}
    assert {"ngm-service", "ngm-replay", "ngm-slam", "ngm-eval", "ngm-bench"} <= names
