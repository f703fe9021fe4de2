"""Classical baselines for the benchmarks (numpy / Open3D / trimesh; no torch).

* :mod:`.tsdf`: TSDF fusion with Open3D's ScalableTSDFVolume, loop-closure mode, CLI
  (the fusion core is in :mod:`.fusion`).
* :mod:`.runs`: the quality and loop-closure runs of the TSDF baseline, with evaluation.
* :mod:`.results`: :func:`~.results.append_result`, shared by every benchmark that records results.
* :mod:`.plots`: the report's matplotlib plots.

Open3D and matplotlib are imported lazily, so importing this package is cheap.
"""
