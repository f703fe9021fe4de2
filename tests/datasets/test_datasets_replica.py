"""Replica / iMAP / NICE-SLAM reader: real files, re-rendering from the mesh, render cache."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image

from ngm_service.datasets import open_dataset
from ngm_service.datasets.replica import ReplicaDataset


def test_office0_scene_dir_and_root_open_the_same_sequence(shared) -> None:
    scene = shared("replica_office0", "office0")
    a = open_dataset(f"replica:{scene}")
    b = open_dataset(f"replica:{scene.parent}")
    assert len(a) == len(b) == 2000 and a.name == "replica/office0"
    assert np.array_equal(a.poses_W_C, b.poses_W_C)
    assert a.source == "render"  # only 4 of the 2000 frames have images
    k = a.intrinsics
    assert (k.width, k.height) == (640, 360)
    assert k == a.native_intrinsics.scaled(640, 360)
    assert a.native_intrinsics.cx == 599.0 and a.native_intrinsics.cy == 339.0
    assert a.gt_mesh_path is not None and a.gt_mesh_path.name == "office0_mesh.ply"
    c = open_dataset(f"replica:{scene}?stride=10&max_frames=7")
    assert len(c) == 7 and np.array_equal(c.poses_W_C[1], a.poses_W_C[10])
    assert c.timestamps_s[1] == pytest.approx(10 / 30)


def test_rerendered_depth_equals_the_real_depth_images(shared) -> None:
    """Validates the pixel-centre convention: median error < 1 mm at 1200x680."""
    scene = shared("replica_office0", "office0")
    real = ReplicaDataset(scene, source="files", max_frames=4)
    rendered = ReplicaDataset(
        scene, source="render", width=1200, height=680, max_frames=4, cache=False
    )
    assert real.intrinsics == rendered.intrinsics
    for i in range(4):
        d_real, d_ren = real[i].depth_m, rendered[i].depth_m
        ok = (d_real > 0) & (d_ren > 0)
        assert ok.mean() > 0.99
        assert np.median(np.abs(d_real[ok] - d_ren[ok])) < 1e-3
        assert np.array_equal(real[i].T_W_C, rendered[i].T_W_C)


def test_real_files_are_read_with_the_json_depth_scale(shared) -> None:
    scene = shared("replica_office0", "office0")
    f = open_dataset(f"replica:{scene}?source=files&max_frames=4")[3]
    assert f.rgb.shape == (680, 1200, 3) and f.rgb.dtype == np.uint8
    raw = np.asarray(Image.open(scene / "results" / "depth000003.png"))
    assert f.depth_m.dtype == np.float32
    assert np.allclose(f.depth_m, raw / 6553.5, atol=1e-6)
    small = open_dataset(f"replica:{scene}?source=files&max_frames=1&width=600&height=340")[0]
    assert small.rgb.shape == (340, 600, 3) and small.depth_m.shape == (340, 600)


def test_renders_are_cached_outside_the_repo(shared) -> None:
    scene = shared("replica_office0", "office0")
    spec = f"replica:{scene}?width=160&height=90&max_frames=3&source=render"
    first = open_dataset(spec)[2]
    assert open_dataset(spec)._cache is None  # created lazily
    ds = open_dataset(spec)
    again = ds[2]
    first_dir = ds._cache.dir
    assert str(first_dir).startswith(os.environ["NGM_CACHE_DIR"])
    assert (first_dir / "frame000002.npz").exists()
    assert ds._caster is None  # served from the cache, no mesh loaded
    assert np.array_equal(first.rgb, again.rgb) and np.array_equal(first.depth_m, again.depth_m)
    other = open_dataset(f"replica:{scene}?width=320&height=180&max_frames=1&source=render")
    other[0]
    assert other._cache.dir != first_dir  # the key depends on the resolution


def test_tiny_replica_layout_written_to_tmp(tmp_path) -> None:
    """Files mode and render mode agree on a layout written from a synthetic scene."""
    synth = open_dataset("synthetic:room?seed=3&frames=5&width=80&height=60")
    root = tmp_path / "Replica"
    (root / "room9" / "results").mkdir(parents=True)
    synth.scene.write_ply(root / "room9_mesh.ply", max_edge_m=None)
    k = synth.intrinsics
    cam = {"w": 80, "h": 60, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "scale": 1000.0}
    (root / "cam_params.json").write_text(json.dumps({"camera": cam}))
    np.savetxt(root / "room9" / "traj.txt", synth.poses_W_C.reshape(-1, 16))
    for i in range(len(synth)):
        f = synth[i]
        Image.fromarray(f.rgb).save(root / "room9" / "results" / f"frame{i:06d}.jpg")
        Image.fromarray(np.round(f.depth_m * 1000).astype(np.uint16)).save(
            root / "room9" / "results" / f"depth{i:06d}.png"
        )
    files = open_dataset(f"replica:{root}?pixel_offset=0")
    assert files.source == "files" and len(files) == 5 and files.intrinsics == k
    assert np.abs(files[4].depth_m - synth[4].depth_m).max() < 6e-4
    rendered = open_dataset(f"replica:{root}?pixel_offset=0&source=render&width=80&height=60")
    d = rendered[4].depth_m
    assert np.median(np.abs(d - synth[4].depth_m)) < 1e-5
    with pytest.raises(FileNotFoundError):
        open_dataset(f"replica:{tmp_path / 'nowhere'}")
