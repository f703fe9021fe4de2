"""Dataset spec strings: ``kind:target?key=value&key=value`` and ``open_dataset``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl

from ngm_service.datasets.base import Dataset

_BOOL_TRUE = {"1", "true", "yes", "on"}
_BOOL_FALSE = {"0", "false", "no", "off"}


def parse_spec(spec: str) -> tuple[str, str, dict[str, str]]:
    """Split ``kind:target?k=v&...`` into ``(kind, target, options)``.

    Args:
        spec: The spec string, e.g. ``replica:../shared/data/replica_office0/office0?stride=2``.

    Returns:
        Lower-case kind, the target (path or scene name) and the raw option strings.

    Raises:
        ValueError: No ``kind:`` prefix.
    """
    kind, sep, rest = spec.partition(":")
    if not sep or not kind:
        raise ValueError(f"dataset spec {spec!r} must look like kind:target[?key=value&...]")
    target, _, query = rest.partition("?")
    options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
    return kind.strip().lower(), target, options


def coerce_options(options: dict[str, str], schema: dict[str, type], spec: str) -> dict[str, Any]:
    """Convert option strings to the types in ``schema`` (int, float, bool, str).

    Raises:
        ValueError: An unknown key or a value that does not parse; the message names both.
    """
    out: dict[str, Any] = {}
    for key, raw in options.items():
        if key not in schema:
            allowed = ", ".join(sorted(schema))
            raise ValueError(f"{spec!r}: unknown option {key!r} (allowed: {allowed})")
        typ = schema[key]
        try:
            if typ is bool:
                low = raw.strip().lower()
                if low not in _BOOL_TRUE | _BOOL_FALSE:
                    raise ValueError(raw)
                out[key] = low in _BOOL_TRUE
            elif typ is str:
                out[key] = raw
            else:
                out[key] = typ(raw)
        except ValueError as exc:
            raise ValueError(f"{spec!r}: option {key}={raw!r} is not a {typ.__name__}") from exc
    return out


def _open_replica(target: str, opts: dict[str, str], spec: str) -> Dataset:
    from ngm_service.datasets.replica import ReplicaDataset

    schema = {
        "width": int,
        "height": int,
        "stride": int,
        "max_frames": int,
        "source": str,
        "cache": bool,
        "scene": str,
        "pixel_offset": float,
        "fps": float,
    }
    return ReplicaDataset(target, **coerce_options(opts, schema, spec))


def _open_tum(target: str, opts: dict[str, str], spec: str) -> Dataset:
    from ngm_service.datasets.tum import TumDataset

    schema = {
        "stride": int,
        "max_frames": int,
        "max_dt_s": float,
        "fx": float,
        "fy": float,
        "cx": float,
        "cy": float,
        "depth_scale": float,
    }
    return TumDataset(target, **coerce_options(opts, schema, spec))


def _open_redwood(target: str, opts: dict[str, str], spec: str) -> Dataset:
    from ngm_service.datasets.redwood import RedwoodDataset

    schema = {"stride": int, "max_frames": int, "log": str, "depth_scale": float, "fps": float}
    return RedwoodDataset(target, **coerce_options(opts, schema, spec))


def _open_orbslam(target: str, opts: dict[str, str], spec: str) -> Dataset:
    from ngm_service.datasets.orbslam import OrbSlamDataset

    schema = {"images": str, "width": int, "height": int, "fps": float}
    return OrbSlamDataset(target, **coerce_options(opts, schema, spec))


def _open_synthetic(target: str, opts: dict[str, str], spec: str) -> Dataset:
    from ngm_service.datasets.synthetic import SyntheticDataset

    schema = {
        "seed": int,
        "frames": int,
        "width": int,
        "height": int,
        "noise": bool,
        "fx": float,
        "fps": float,
        "rooms": int,
        "laps": float,
    }
    return SyntheticDataset(target or "room", **coerce_options(opts, schema, spec))


_OPENERS: dict[str, Callable[[str, dict[str, str], str], Dataset]] = {
    "replica": _open_replica,
    "tum": _open_tum,
    "redwood": _open_redwood,
    "orbslam": _open_orbslam,
    "synthetic": _open_synthetic,
}


def open_dataset(spec: str) -> Dataset:
    """Open a dataset from a spec string.

    Specs: ``replica:PATH``, ``tum:PATH``, ``redwood:PATH``, ``orbslam:PATH``,
    ``synthetic:room`` and ``synthetic:apartment``, each with ``?key=value&...`` options
    (see docs/datasets.md). Relative paths are relative to the working directory.

    Args:
        spec: The spec string.

    Returns:
        The dataset (frames load lazily).

    Raises:
        ValueError: Unknown kind or option.
        FileNotFoundError: The data is not there.
    """
    kind, target, opts = parse_spec(spec)
    opener = _OPENERS.get(kind)
    if opener is None:
        raise ValueError(f"unknown dataset kind {kind!r} in {spec!r}; known: {sorted(_OPENERS)}")
    return opener(target, opts, spec)
