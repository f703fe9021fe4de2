"""A new user's first start: ``serve`` and ``ngm-replay`` at its defaults, in a fresh
environment (empty kernel caches, empty temp folder), both real processes.

The service is ready at once and warms up meanwhile: the replay succeeds at its default
``--ready-timeout``, its first keyframe is acknowledged within 10 s of the start of ``serve``,
it says once that the service is warming, every keyframe it sent is stored, and the service
then stops cleanly (exit 0, nothing after ``bye``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ngm_service.bench.first_start import DEFAULT_SCENE, fresh_env, one_start

pytestmark = pytest.mark.slow

FIRST_ACK_BAR_S = 10.0


def test_first_start_with_empty_caches_maps_at_once(tmp_path: Path) -> None:
    env = fresh_env(tmp_path)
    result = one_start(DEFAULT_SCENE, env, tmp_path, full_speed_timeout_s=0.0)
    assert result["replay_rc"] == 0, result["replay_stderr"]
    assert result["first_ack_s"] is not None and result["first_ack_s"] <= FIRST_ACK_BAR_S, result
    assert result["keyframes"] and result["stored"] == result["keyframes"], result
    notes = [ln for ln in result["replay_stderr"].splitlines() if "warming up" in ln]
    assert len(notes) == 1, result["replay_stderr"]
    assert "numba query kernels" in notes[0]
    assert result["warming_after_replay"], "empty caches: the kernels were still compiling"
    assert result["clean_exit"], (result["exit_code"], result["after_bye"])
    kernels = tmp_path / "cache" / "kernels"
    assert (kernels / "numba").is_dir() and (kernels / "torchinductor").is_dir()
