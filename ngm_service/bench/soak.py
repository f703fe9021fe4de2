"""``ngm-bench soak``: the long-run soak (``ngm_service.transport.soak``) as a result record.

Same options as ``python -m ngm_service.transport.soak``; without ``--connect`` it starts the
service itself with the caps on (keyframe RAM cap with spill, periodic checkpoints, log
compaction). The report (with its timeline: RSS, fields, keyframes, SDF p50/p99 per window,
checkpoints and log MiB on disk) is appended to ``benchmarks/results/<date>-soak.json`` unless
``--no-record``; ``benchmarks/report.py`` draws the RSS-over-time plot from it.

Example (the issue's 30-minute run):
    ngm-bench soak --seconds 1800
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result, strict_json
from ngm_service.transport.soak import add_arguments, bad, run_from_args

SUMMARY_KEYS = (
    "seconds",
    "queries",
    "sdf_p50_ms",
    "sdf_p99_ms",
    "sdf_p99_ms_window_max",
    "busy_fraction",
    "wrong_answers",
    "errors",
    "ingest_errors",
    "fields_end",
    "keyframes_end",
    "map_stopped_growing_s",
    "rss_mb_start",
    "rss_mb_at_growth_stop",
    "rss_mb_max",
    "rss_max_over_start_after_growth",
    "checkpoints_written",
    "checkpoints_kept",
    "wal_mb_max",
    "wal_mb_end",
    "wal_segments_deleted",
)
"""Fields of the record printed without ``--json``."""


def add_soak_parser(sub: Any) -> None:
    """Register ``ngm-bench soak`` on the subcommand parsers."""
    p = sub.add_parser("soak", help="long soak: SDF clients + ingest, RSS/checkpoints/log sampled")
    _add(p)
    p.set_defaults(run=main)


def _add(p: argparse.ArgumentParser) -> None:
    add_arguments(p)
    p.add_argument("--results-dir", type=Path, default=None, help="default benchmarks/results")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")


def main(args: argparse.Namespace) -> int:
    """Run the soak, append the record (unless ``--no-record``), print; 1 on errors."""
    log = None if args.json else (lambda m: print(m, file=sys.stderr, flush=True))
    record = {"bench": "soak", "method": "ours", **run_from_args(args, log)}
    if not args.no_record:
        path = append_result("soak", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        record["results_file"] = str(path)
    if args.json:
        print(json.dumps(strict_json(record)))
    else:
        print("  ".join(f"{k}={record.get(k)}" for k in (*SUMMARY_KEYS, "results_file")))
    return 1 if bad(record) else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m ngm_service.bench.soak", description=__doc__)
    _add(parser)
    sys.exit(main(parser.parse_args()))
