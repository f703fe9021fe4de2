"""The one settings root: composes every package's config, read from profile, YAML and env.

Precedence (highest first): explicit overrides, ``NGM_*`` environment variables (nested with
``__``, e.g. ``NGM_TRAINING__FIELDS_PER_STEP=8``), the user's YAML file, the profile's YAML
file (``ngm_service/profiles/<name>.yaml``), the defaults next to each package.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict
from pydantic_settings import SettingsError as SourceError

from ngm_service.core.redact import redact
from ngm_service.engine.config import EngineConfig
from ngm_service.map.config import MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.storage.config import StorageConfig
from ngm_service.training.config import TrainingConfig
from ngm_service.transport.config import TransportConfig

PROFILE_DIR = Path(__file__).parent / "profiles"
DEFAULT_PROFILE = "cpu"


class SettingsError(ValueError):
    """Invalid settings: names every offending field and why."""


class NgmSettings(BaseSettings):
    """Effective settings of one service instance."""

    model_config = SettingsConfigDict(
        env_prefix="NGM_",
        env_nested_delimiter="__",
        extra="forbid",
        frozen=True,
        use_attribute_docstrings=True,
    )

    profile: str = DEFAULT_PROFILE
    """Name of the profile the settings started from."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Compute device: auto takes CUDA when usable, else CPU."""
    seed: int = 0
    """Global random seed."""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    """Logging level of the service."""
    torch_threads: int | None = Field(None, ge=1)
    """Intra-op threads of torch on CPU (None = torch's default)."""
    cache_dir: Path | None = None
    """Where compiled kernels (numba, torch inductor, Triton) are kept across starts, under
    ``<cache_dir>/kernels`` (None: ``${XDG_CACHE_HOME:-~/.cache}/ngm``; env ``NGM_CACHE_DIR``;
    ``NUMBA_CACHE_DIR``, ``TORCHINDUCTOR_CACHE_DIR``, ``TRITON_CACHE_DIR`` win where set)."""
    map: MapConfig = MapConfig()
    training: TrainingConfig = TrainingConfig()
    queries: QueryConfig = QueryConfig()
    storage: StorageConfig = StorageConfig()
    engine: EngineConfig = EngineConfig()
    transport: TransportConfig = TransportConfig()

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # Files are merged into init kwargs by load_settings; env must still win over them,
        # so env comes first and the file-derived values arrive through _FileSource.
        return (init_settings, env_settings, _FileSource(settings_cls))


class _FileSource(PydanticBaseSettingsSource):
    """Profile + user YAML, merged; set by load_settings for the duration of one load."""

    data: dict[str, Any] = {}

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return self.data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_FileSource.data)


def available_profiles() -> list[str]:
    """Names of the profile files shipped with the service."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def read_settings_yaml(path: Path) -> dict[str, Any]:
    """The mapping a settings YAML file holds.

    Raises:
        SettingsError: The file cannot be read or parsed, or holds no mapping.
    """
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise SettingsError(f"cannot read settings file {path}: {exc}") from None
    except yaml.YAMLError as exc:
        raise SettingsError(f"cannot read settings file {path}: {_yaml_reason(exc)}") from None
    if not isinstance(data, dict):
        raise SettingsError(f"settings file {path} must hold a mapping, got {type(data).__name__}")
    return data


def deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``top`` merged in, nested dicts key by key (``top`` wins); neither is
    changed."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def load_settings(
    profile: str | None = None,
    config_file: str | Path | None = None,
    **overrides: Any,
) -> NgmSettings:
    """Build the effective settings.

    Args:
        profile: Profile name (``cpu``, ``paper``, ...); None uses ``NGM_PROFILE`` or ``cpu``.
        config_file: Optional YAML file whose values override the profile's.
        **overrides: Top-level values (nested dicts allowed) that override everything.

    Returns:
        The validated settings.

    Raises:
        SettingsError: Unknown profile, unreadable file or invalid values (each field named).
    """
    import os

    name = profile or os.environ.get("NGM_PROFILE") or DEFAULT_PROFILE
    path = PROFILE_DIR / f"{name}.yaml"
    if not path.is_file():
        raise SettingsError(f"unknown profile {name!r}; available: {available_profiles()}")
    data = read_settings_yaml(path)
    if config_file is not None:
        data = deep_merge(data, read_settings_yaml(Path(config_file)))
    data["profile"] = name
    _FileSource.data = data
    try:
        return NgmSettings(**overrides)
    except ValidationError as exc:
        raise SettingsError(describe_validation_error(exc)) from None
    except SourceError as exc:  # e.g. an NGM_* variable that is not valid JSON
        cause = exc.__cause__
        why = f": {cause.msg} at char {cause.pos}" if hasattr(cause, "pos") else ""
        raise SettingsError(f"invalid settings: {exc}{why}") from None
    finally:
        _FileSource.data = {}


def describe_validation_error(exc: ValidationError, prefix: tuple[str, ...] = ()) -> str:
    """One line per error: the field, why, and what was given, secrets masked.

    pydantic's own text quotes each raw input (``input_value=``), which for an ``auth``
    section holds the password; here every input goes through `ngm_service.core.redact`.

    Args:
        exc: The error.
        prefix: Where the validated model sits in the settings (e.g. ``("transport",)``).
    """
    lines = []
    for err in exc.errors(include_url=False):
        loc = (*prefix, *err["loc"])
        got = redact(err.get("input"), loc)
        lines.append(f"{'.'.join(str(p) for p in loc)}: {err['msg']} (got {got!r})")
    return "invalid settings:\n  " + "\n  ".join(lines)


def _yaml_reason(exc: yaml.YAMLError) -> str:
    """The parser's reason and position, without its snippet of the line (it may hold a
    password)."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        what = exc.problem or exc.context or "not valid YAML"
        return f"not valid YAML ({what}{where})"
    return "not valid YAML"


def settings_as_yaml(settings: NgmSettings) -> str:
    """The settings as YAML text (for ``ngm-service dump-config``)."""
    return yaml.safe_dump(settings.model_dump(mode="json"), sort_keys=False)
