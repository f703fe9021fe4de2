"""``ngm-eval`` prints one JSON object with exactly the metric keys."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ngm_service.datasets import open_dataset
from ngm_service.eval import METRIC_KEYS
from ngm_service.eval.cli import main


def _run(capsys, *argv: str) -> dict:
    assert main(list(argv)) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    return json.loads(out[0])


def test_cli_with_and_without_a_trajectory(tmp_path, capsys) -> None:
    ds = open_dataset("synthetic:room?seed=4&frames=24&width=64&height=48")
    gt = ds.scene.write_ply(tmp_path / "gt.ply", max_edge_m=None)
    res = _run(capsys, "--pred", str(gt), "--gt", str(gt), "--json", "--samples", "20000")
    assert tuple(res) == METRIC_KEYS and all(isinstance(v, float) for v in res.values())
    assert res["acc_ratio_5cm"] > 0.5  # 20k samples on ~130 m^2: well below the 5 cm floor
    np.save(tmp_path / "traj.npy", ds.poses_W_C)
    np.savetxt(tmp_path / "traj.txt", ds.poses_W_C.reshape(-1, 16))
    (tmp_path / "cam.json").write_text(json.dumps(ds.intrinsics.to_dict()))
    args = ["--pred", str(gt), "--gt", str(gt), "--intrinsics", str(tmp_path / "cam.json")]
    a = _run(
        capsys, *args, "--trajectory", str(tmp_path / "traj.npy"), "--json", "--samples", "20000"
    )
    b = _run(
        capsys, *args, "--trajectory", str(tmp_path / "traj.txt"), "--json", "--samples", "20000"
    )
    assert a == b and tuple(a) == METRIC_KEYS and a["f1_5cm"] > 0.5
    assert (
        main(["--pred", str(gt), "--gt", str(gt), "--trajectory", str(tmp_path / "traj.npy")]) == 2
    )
    assert main(["--pred", str(gt), "--gt", str(gt), "--no-cull", "--samples", "5000"]) == 0
    assert "f1_5cm" in capsys.readouterr().out


def test_done_criterion_on_the_replica_office0_mesh(shared, capsys) -> None:
    mesh = shared("replica_office0", "office0_mesh.ply")
    res = _run(capsys, "--pred", str(mesh), "--gt", str(mesh), "--json")
    assert res["f1_5cm"] == 1.0
    assert 0.35 < res["f1_1cm"] < 0.55  # the 200k-sample floor the issue describes


@pytest.mark.parametrize("bad", ["--samples=abc"])
def test_cli_rejects_bad_arguments(bad: str) -> None:
    with pytest.raises(SystemExit):
        main(["--pred", "a.ply", "--gt", "b.ply", bad])
