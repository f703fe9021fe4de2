"""Composition root: settings -> storage -> map -> trainer -> engine -> transport."""

from __future__ import annotations

import argparse
import sys

from ngm_service.config import NgmSettings


def serve(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Run the service until SIGINT/SIGTERM."""
    print("ngm-service serve: not implemented yet (issue 3)", file=sys.stderr)
    return 3


def demo(args: argparse.Namespace, settings: NgmSettings) -> int:
    """Run the end-to-end demo."""
    print("ngm-service demo: not implemented yet (issue 3)", file=sys.stderr)
    return 3


def status(args: argparse.Namespace) -> int:
    """Print a running service's status as JSON."""
    print("ngm-service status: not implemented yet (issue 3)", file=sys.stderr)
    return 3
