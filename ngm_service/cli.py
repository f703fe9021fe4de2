"""``ngm-service``: serve, demo, warm-up, status, dump-config, acl, check."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _add_settings_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=None, help="settings profile (cpu, paper); default cpu")
    p.add_argument("--config", default=None, help="YAML file overriding the profile")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default=None)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ngm-service",
        description="Neural Graph Map mapping service: a dense, loop-closure-consistent neural "
        "map behind a Zenoh API.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run the service")
    _add_settings_args(serve)
    serve.add_argument(
        "--connect",
        action="append",
        default=None,
        help="join an existing Zenoh router instead of opening one (repeatable)",
    )
    serve.add_argument(
        "--listen",
        action="append",
        default=None,
        help="listen endpoint of the embedded router (default tcp/127.0.0.1:7447)",
    )
    serve.add_argument("--map-id", default=None, help="map id (keys under ngm/<map-id>/)")
    serve.add_argument("--data-dir", default=None, help="directory for the log and checkpoints")
    serve.add_argument("--mode", choices=["continuous", "lockstep"], default=None)
    serve.add_argument(
        "--insecure",
        action="store_true",
        help="listen beyond loopback without authentication all the same (anyone who reaches "
        "the port may reset the map; transport.auth.insecure; docs/deployment.md)",
    )

    demo = sub.add_parser("demo", help="end-to-end demo on a synthetic multi-room loop")
    _add_settings_args(demo)
    demo.add_argument("--out", default="ngm-demo-out", help="output folder")
    demo.add_argument("--frames", type=int, default=None, help="frames of the synthetic loop")
    demo.add_argument("--quick", action="store_true", help="tiny budget (for tests)")

    warm = sub.add_parser(
        "warm-up",
        help="compile the kernels of a profile and device into the kept cache (a later serve "
        "starts at full speed) and say how long it took",
    )
    _add_settings_args(warm)
    warm.add_argument("--json", action="store_true", help="print the report as JSON")

    status = sub.add_parser("status", help="print a running service's status as JSON")
    status.add_argument("--connect", required=True, help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    status.add_argument("--map-id", default="default")
    status.add_argument("--timeout", type=float, default=5.0, help="seconds to wait")

    dump = sub.add_parser("dump-config", help="print the effective settings as YAML")
    _add_settings_args(dump)

    acl = sub.add_parser(
        "acl", help="print the access_control block of transport.access for a Zenoh router"
    )
    _add_settings_args(acl)

    check = sub.add_parser("check", help="report versions, CUDA and the chosen device")
    _add_settings_args(check)
    check.add_argument("--json", action="store_true", help="print JSON")
    return parser


def _settings(args: argparse.Namespace, **overrides):
    from ngm_service.config import load_settings

    if getattr(args, "device", None):
        overrides["device"] = args.device
    return load_settings(args.profile, args.config, **overrides)


def _check(args: argparse.Namespace) -> int:
    import platform
    from importlib.metadata import version as _version

    import torch

    from ngm_service.core.device import choose_device, cuda_usable

    settings = _settings(args)
    try:
        device = str(choose_device(settings.device))
    except RuntimeError as exc:
        device = f"unavailable ({exc})"
    report = {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "zenoh": _version("eclipse-zenoh"),
        "cuda_available": bool(torch.cuda.is_available()),
        "cuda_usable": cuda_usable(),
        "cuda_device": torch.cuda.get_device_name(0) if cuda_usable() else None,
        "device_preference": settings.device,
        "device": device,
        "profile": settings.profile,
        "torch_threads": torch.get_num_threads(),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for key, value in report.items():
            print(f"{key:18s} {value}")
    return 0 if not device.startswith("unavailable") else 1


def _acl(args: argparse.Namespace) -> int:
    """Print the roles' ACL as JSON (for an external router's config); 2 without roles."""
    from ngm_schemas import MapKeys
    from ngm_service.transport.access import acl_settings

    tc = _settings(args).transport
    if tc.access is None:
        print("ngm-service acl: no transport.access roles in the settings", file=sys.stderr)
        return 2
    print(json.dumps(acl_settings(MapKeys(tc.map_id), tc.access), indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ngm-service`` console script."""
    args = _parser().parse_args(argv)
    from ngm_service.config import SettingsError
    from ngm_service.core.errors import IncompatibleState

    try:
        if args.command == "dump-config":
            from ngm_service.config import settings_as_yaml

            print(settings_as_yaml(_settings(args)), end="")
            return 0
        if args.command == "check":
            return _check(args)
        if args.command == "acl":
            return _acl(args)
        if args.command == "warm-up":
            from ngm_service import kernel_warm_up

            return kernel_warm_up.main(args, _settings(args))
        if args.command == "demo":
            from ngm_service import demo

            return demo.main(args, _settings(args))
        from ngm_service import app

        if args.command == "serve":
            return app.serve(args, _settings(args))
        if args.command == "status":
            return app.status(args)
    except (SettingsError, IncompatibleState) as exc:  # bad settings, or a data dir of others
        print(f"ngm-service: {exc}", file=sys.stderr)
        return 2
    return 2


_LONG_RUNNING = {"serve", "demo"}
"""Commands that leave torch's background compile threads behind (``core.compiled``)."""


def entry(argv: Sequence[str] | None = None) -> None:
    """The ``ngm-service`` console script: :func:`main`, then exit.

    ``serve`` and ``demo`` end without the interpreter's finalisation: a background compile
    (torch.compile in a daemon thread) may still run inside torch's C++ code, and a daemon
    thread that wakes during finalisation is unwound through it, which aborts the process
    ("terminate called without an active exception", exit 134) after a clean shutdown.
    Everything is stopped, checkpointed and closed by then; logs and stdio are flushed first.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    code = main(args)
    command = next((a for a in args if not a.startswith("-")), None)
    if command in _LONG_RUNNING:
        from ngm_service.process_setup import exit_now

        exit_now(code)
    sys.exit(code)


if __name__ == "__main__":
    entry()
