"""Mutation check: does the suite catch a wrong answer? ``python -m tests.mutation [-k NAME]``.

Each break of ``BREAKS`` is applied to a temporary copy of the repository (the files git
tracks, plus uncommitted changes), then the tests that should catch it run against the copy
(``PYTHONPATH`` puts the copy's packages first, subprocesses included). One line per break:
``caught`` (a test failed) or ``NOT CAUGHT``; the exit code is 1 when any break was not
caught. A control run first checks that the same tests pass on the unbroken copy (exit code 2
if not), so that ``caught`` means the break and not the copy. A break whose text is missing
from the code is ``STALE`` (the code moved: update the break), also exit code 1. Takes about
ten minutes on 2 cores (each break runs its tests once).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Break:
    """One deliberate fault: replace ``old`` by ``new`` in ``path`` (exactly one match)."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


_WIRE = ("tests/client/test_wire_values.py",)
_BUSY = "        from ngm_service.core.errors import Overloaded; raise Overloaded('busy')"
BREAKS: tuple[Break, ...] = (
    Break(
        "SDF negated on the way out",
        "ngm_service/transport/convert.py",
        "sdf_m=_arr(res.sdf_m, np.float32),",
        "sdf_m=_arr(-res.sdf_m, np.float32),",
        _WIRE,
    ),
    Break(
        "rendered depth zeroed on the way out",
        "ngm_service/transport/convert.py",
        "_arr(res.depth_m, np.float32)",
        "_arr(0 * res.depth_m, np.float32)",
        _WIRE,
    ),
    Break(
        "rendered colour zeroed on the way out",
        "ngm_service/transport/convert.py",
        'rgb=_arr(res.rgb, np.uint8) if "rgb"',
        'rgb=_arr(0 * res.rgb, np.uint8) if "rgb"',
        _WIRE,
    ),
    Break(
        "mesh vertices x2 on the way out (arrays)",
        "ngm_service/transport/convert.py",
        "vertices=_arr(res.vertices_W, np.float32) if arrays else None,",
        "vertices=_arr(2 * res.vertices_W, np.float32) if arrays else None,",
        _WIRE,
    ),
    Break(
        "mesh vertices x2 in the PLY/GLB file",
        "ngm_service/queries/mesh_weld.py",
        "vertices=mesh.vertices_W, faces=mesh.faces,",
        "vertices=2 * mesh.vertices_W, faces=mesh.faces,",
        _WIRE,
    ),
    Break(
        "colour target BGR-swapped in the training loss",
        "ngm_service/training/losses.py",
        "l_color = _masked_mean((color - rgb).abs().mean(-1), gated)",
        "l_color = _masked_mean((color - rgb.flip(-1)).abs().mean(-1), gated)",
        ("tests/queries/test_trained_room.py",),
    ),
    Break(
        "TSDF loss target at half metric scale",
        "ngm_service/training/losses.py",
        "l_tsdf = _masked_mean((sdf_m - ahead).square(), tsdf_mask)",
        "l_tsdf = _masked_mean((sdf_m - 0.5 * ahead).square(), tsdf_mask)",
        ("tests/queries/test_trained_room.py",),
    ),
    Break(
        "Adam moments zeroed on restore",
        "ngm_service/map/field_bank.py",
        'k: (m.to(dev).clone(), v.to(dev).clone()) for k, (m, v) in d["moments"].items()',
        'k: (0 * m.to(dev), 0 * v.to(dev)) for k, (m, v) in d["moments"].items()',
        ("tests/storage/test_restart_training.py",),
    ),
    Break(
        "graph endpoint always BUSY",
        "ngm_service/transport/handlers.py",
        '"""``GraphUpdateMsg`` -> ``Ack`` once applied (a repeated ``seq``: ``duplicate``)."""',
        '"""``GraphUpdateMsg`` -> ``Ack``."""\n' + _BUSY,
        ("tests/hardening/test_crash_recovery.py",),
    ),
    Break(
        "99 % of SDF queries answered BUSY",
        "ngm_service/transport/handlers.py",
        '"""``SdfRequest`` -> ``SdfReply``."""',
        '"""``SdfRequest`` -> ``SdfReply``."""\n'
        "        import random\n"
        "        if random.random() < 0.99:\n    " + _BUSY,
        ("tests/hardening/test_soak.py",),
    ),
    Break(
        "all pose validation removed",
        "schemas/ngm_schemas/pose.py",
        "    T = np.asarray(rows, dtype=np.float64)\n",
        "    return rows\n    T = np.asarray(rows, dtype=np.float64)\n",
        ("tests/hardening/test_hostile_valid.py",),
    ),
    Break(
        "intake: a keyframe of another image size acked, then dropped",
        "ngm_service/engine/engine.py",
        "self._image_size.check(cmd.keyframe.depth_m)  # before the log and the ack",
        "pass",
        ("tests/client/test_ack_means_stored.py",),
    ),
    Break(
        "intake: a render size of 0 taken as the camera's size",
        "clients/ngm_client/results.py",
        'w = int(vals["width"] if width is None else width)',
        'w = int(width or vals["width"])',
        ("tests/client/test_ack_means_stored.py",),
    ),
    Break(
        "prior fused with the sign of the SDF flipped",
        "ngm_service/map/numba_prior.py",
        "                    sdf = d - zc\n",
        "                    sdf = zc - d\n",
        ("tests/queries/test_map_quality.py",),
    ),
    Break(
        "loop closure recomposes field poses in the wrong order",
        "ngm_service/map/anchoring.py",
        "T_W_F = self._pose_table(par[ids]) @ self._T_K_F[ids]",
        "T_W_F = self._T_K_F[ids] @ self._pose_table(par[ids])",
        ("tests/queries/test_map_quality.py",),
    ),
)


def _copy_repo(dest: Path) -> None:
    """The tracked and untracked-but-not-ignored files of the checkout, as they are now."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT, check=True, capture_output=True,
    ).stdout  # fmt: skip
    for rel in filter(None, out.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            target = dest / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, target)


def _apply(copy: Path, brk: Break) -> bool:
    path = copy / brk.path
    text = path.read_text(encoding="utf-8")
    if text.count(brk.old) != 1:
        return False
    path.write_text(text.replace(brk.old, brk.new), encoding="utf-8")
    return True


def run_break(brk: Break | None, tests: tuple[str, ...], workdir: Path) -> tuple[str, float]:
    """Apply ``brk`` (None: the control, nothing broken) to a fresh copy and run ``tests``:
    (verdict, seconds)."""
    copy = workdir / "repo"
    shutil.rmtree(copy, ignore_errors=True)
    _copy_repo(copy)
    if brk is not None and not _apply(copy, brk):
        return "STALE", 0.0
    env = dict(os.environ)
    paths = [str(copy), str(copy / "schemas"), str(copy / "clients")]
    env["PYTHONPATH"] = os.pathsep.join([*paths, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["NUMBA_CACHE_DIR"] = str(workdir / "numba-cache")  # not the real tree's cache
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    t0 = time.monotonic()
    done = subprocess.run(cmd, cwd=copy, env=env, capture_output=True, text=True)
    seconds = time.monotonic() - t0
    if done.returncode == 1:
        return "caught", seconds
    if done.returncode == 0:
        return "NOT CAUGHT", seconds
    tail = (done.stdout + done.stderr).strip().splitlines()[-3:]
    return f"ERROR (pytest exit {done.returncode}: {' | '.join(tail)})", seconds


def main(argv: list[str] | None = None) -> int:
    """Run the breaks; print one line each; exit 1 unless every break was caught."""
    p = argparse.ArgumentParser(prog="python -m tests.mutation", description=__doc__)
    p.add_argument("-k", default=None, help="only breaks whose name contains this")
    args = p.parse_args(argv)
    breaks = [b for b in BREAKS if args.k is None or args.k.lower() in b.name.lower()]
    bad = 0
    with tempfile.TemporaryDirectory(prefix="ngm-mutation-") as tmp:
        # the control: the same tests on the unbroken copy pass, so "caught" means the break
        union = tuple(dict.fromkeys(t for b in breaks for t in b.tests))
        verdict, seconds = run_break(None, union, Path(tmp))
        print(f"control: the {len(union)} test files pass unbroken: {verdict == 'NOT CAUGHT'} "
              f"({seconds:.0f} s)", flush=True)  # fmt: skip
        if verdict != "NOT CAUGHT":
            print("the unbroken copy fails its tests: fix that first", flush=True)
            return 2
        for brk in breaks:
            verdict, seconds = run_break(brk, brk.tests, Path(tmp))
            bad += verdict != "caught"
            print(f"{verdict:>10}  {brk.name}  ({', '.join(brk.tests)}; {seconds:.0f} s)",
                  flush=True)  # fmt: skip
    print(f"{len(breaks) - bad} of {len(breaks)} breaks caught", flush=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
