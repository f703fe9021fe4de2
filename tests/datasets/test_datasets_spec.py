"""Spec strings and the cheap package import."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ngm_service.datasets import Dataset, open_dataset, parse_spec


def test_parse_spec_splits_kind_target_and_options() -> None:
    assert parse_spec("replica:../data/office0?width=640&height=360") == (
        "replica",
        "../data/office0",
        {"width": "640", "height": "360"},
    )
    assert parse_spec("synthetic:room") == ("synthetic", "room", {})
    with pytest.raises(ValueError, match="kind:target"):
        parse_spec("no-kind-here")


def test_open_dataset_validates_kinds_and_options() -> None:
    with pytest.raises(ValueError, match="unknown dataset kind"):
        open_dataset("kinect:/dev/null")
    with pytest.raises(ValueError, match="unknown option 'colour'"):
        open_dataset("synthetic:room?colour=1")
    with pytest.raises(ValueError, match="frames=ten"):
        open_dataset("synthetic:room?frames=ten")
    with pytest.raises(ValueError, match="unknown synthetic scene"):
        open_dataset("synthetic:castle")
    ds = open_dataset("synthetic:room?frames=3&width=16&height=12&noise=false")
    assert isinstance(ds, Dataset) and len(ds) == 3 and ds.poses_W_C.shape == (3, 4, 4)
    assert [f.index for f in ds] == [0, 1, 2]
    assert ds[-1].index == 2
    with pytest.raises(IndexError):
        ds[3]


def test_importing_the_packages_is_cheap() -> None:
    code = (
        "import sys, ngm_service.datasets, ngm_service.eval\n"
        "heavy = {'trimesh', 'scipy', 'embreex', 'PIL', 'torch'} & set(sys.modules)\n"
        "assert not heavy, heavy\n"
        "assert not any(m.startswith('ngm_service.core') for m in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
