"""``ngm-replay`` streams a simulated SLAM timeline into a real service."""

from __future__ import annotations

import json

from ngm_client import NgmClient
from ngm_frontends.replay import main, replay_timeline
from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

SPEC = "synthetic:room?frames=24&width=48&height=36"


def test_replay_sends_keyframes_graph_updates_and_frames(make_service, zrouter: str) -> None:
    make_service(engine={"mode": "lockstep"})
    timeline = simulate_slam(open_dataset(SPEC), SlamSimConfig(keyframe_every=3))
    seen: list[int] = []
    with NgmClient.connect(zrouter, timeout_s=60.0) as ngm:
        ngm.wait_until_ready(30.0)
        stats = replay_timeline(
            ngm, timeline, progress=False, before_graph_update=lambda ev: seen.append(ev.seq)
        )
        status = ngm.status()
    assert stats.keyframes == status.keyframes > 0
    assert stats.graph_updates == len(seen) >= 1
    assert status.last_graph_seq == seen[-1]
    assert stats.frames == 24


def test_replay_cli_writes_the_mesh(make_service, zrouter: str, tmp_path, capsys) -> None:
    make_service(engine={"mode": "lockstep"})
    out = tmp_path / "map.ply"
    rc = main(
        [
            SPEC,
            "--connect",
            zrouter,
            "--lockstep",
            "--keyframe-every",
            "3",
            "--mesh-out",
            str(out),
            "--voxel-size",
            "0.25",
            "--no-progress",
        ]
    )
    assert rc == 0
    assert out.read_bytes().startswith(b"ply")
    assert json.loads(capsys.readouterr().out)["keyframes"] >= 2
