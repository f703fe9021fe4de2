"""``ngm-bench ablation``: ``ngm-bench live`` on one scene with each kept lever turned off.

Levers (docs/method.md): the explicit TSDF prior per field (``map.prior.enabled``), keyframes on
view change in the front-end (0.3 m or 10 degrees since the last one), and new fields planned
from every 4th pixel row and column (``map.instantiation_stride``: a speed lever, measured by
the training it leaves time for). Each variant is one ``live`` run (same scene, poses, rate and
settle time); the record (kind ``ablation``) is the ``live`` record with ``ablation`` (the
variant's name) and ``ablation_config`` (its settings). The report plots F1 against seconds
since the stream started: at the end of the stream and after settling.

Output: one JSON line per variant as it finishes (with ``--json``; else a summary line).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

from ngm_service.bench.baselines.results import strict_json
from ngm_service.bench.live import live_namespace, run_live, summary_line
from ngm_service.config import deep_merge, read_settings_yaml

VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    # name: (settings over the profile, live options)
    "all levers": ({}, {}),
    "no prior": ({"map": {"prior": {"enabled": False}}}, {}),
    "no view-change keyframes": ({}, {"keyframe_trans": None, "keyframe_rot": None}),
    "fields planned from every pixel": ({"map": {"instantiation_stride": 1}}, {}),
}
"""The runs of the ablation."""


def add_ablation_parser(sub: Any) -> None:
    """Register ``ngm-bench ablation`` on the subcommand parsers."""
    p = sub.add_parser("ablation", help="ngm-bench live with each kept lever off")
    p.add_argument("--scene", required=True, help="dataset spec with a GT mesh")
    p.add_argument("--poses", choices=("gt", "drift-closed"), default="gt")
    p.add_argument("--seed", type=int, default=0, help="SLAM drift seed and evaluation seed")
    p.add_argument("--rate", type=float, default=30.0, help="sensor frame rate, Hz")
    p.add_argument("--settle-s", type=float, default=20.0, help="training after the stream, s")
    p.add_argument("--profile", default="cpu", help="settings profile of the service")
    p.add_argument(
        "--config", type=Path, default=None, help="extra settings YAML under each variant's"
    )
    p.add_argument("--samples", type=int, default=200_000, help="surface samples per mesh")
    p.add_argument(
        "--variants",
        default=None,
        help=f"comma-separated subset of: {', '.join(VARIANTS)} (default: all)",
    )
    p.add_argument("--json", action="store_true", help="print each record as one JSON line")
    p.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(run=main)


def pick_variants(selection: str | None) -> list[str]:
    """The variants named by ``--variants`` (all by default).

    Raises:
        ValueError: A name that is not a variant.
    """
    if not selection:
        return list(VARIANTS)
    names = [s.strip() for s in selection.split(",") if s.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    return names


def variant_config(name: str, base: Path | None, folder: Path) -> Path | None:
    """The settings file of variant ``name``: ``base`` (may be None) with the variant's
    settings merged in, written to ``folder``; ``base`` itself when the variant changes none."""
    settings = VARIANTS[name][0]
    if not settings:
        return base
    values = {} if base is None else read_settings_yaml(base)
    path = folder / f"{name.replace(' ', '_')}.yaml"
    path.write_text(yaml.safe_dump(deep_merge(values, settings)), encoding="utf-8")
    return path


def run_variant(args: argparse.Namespace, name: str, tmp: Path) -> dict[str, Any]:
    """One ``live`` run of variant ``name``; its record, tagged."""
    settings, options = VARIANTS[name]
    config = variant_config(name, args.config, tmp)
    live = live_namespace(
        args.scene,
        poses=args.poses,
        seed=args.seed,
        rate=args.rate,
        settle_s=args.settle_s,
        profile=args.profile,
        config=config,
        samples=args.samples,
        quiet=args.quiet,
        **options,
    )
    rec = run_live(live)
    rec["ablation"] = name
    rec["ablation_config"] = {"settings": settings, "live": options}
    return rec


def main(args: argparse.Namespace) -> int:
    """Run ``ngm-bench ablation``; exit code 2 on a bad ``--variants``."""
    try:
        names = pick_variants(args.variants)
    except ValueError as exc:
        print(f"ngm-bench ablation: {exc}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="ngm-ablation-") as tmp:
        for name in names:
            rec = run_variant(args, name, Path(tmp))
            if not args.no_record:
                from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

                append_result("ablation", rec, Path(args.results_dir or DEFAULT_RESULTS_DIR))
            line = json.dumps(strict_json(rec)) if args.json else f"[{name}] {summary_line(rec)}"
            print(line, flush=True)
    return 0
