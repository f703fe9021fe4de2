"""Keep secrets (passwords) out of error messages and logs.

Two layers:

- `redact` masks the secret parts of a settings value by where it sits: keys that name a
  secret (``password``, ``secret``, ``token``, ...) anywhere, and inside an ``auth`` section
  every value but the few known to be public (``user``, ``password_file``, ...). Serialized
  text that mentions a secret word (an unparsed ``NGM_TRANSPORT`` JSON, say) is masked whole.
- `register_secret` remembers a secret the process holds (the auth password once settings are
  valid); `scrub` replaces every remembered one in a text, and `RedactingFilter` does it to
  every log record (message, arguments and traceback) of the handler it sits on.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import Any

MASK = "**********"
"""What a secret is replaced with (the mask pydantic's ``SecretStr`` prints)."""

_SECRET_WORDS = ("pass", "pwd", "secret", "token", "credential")
_SECRET_SECTIONS = frozenset({"auth"})
_PUBLIC_KEYS = frozenset({"user", "password_file", "dictionary_file", "insecure"})
_MIN_SCRUB_LEN = 4  # shorter remembered secrets would mangle every log line

_known: set[str] = set()
_known_lock = threading.Lock()


def _names_secret(key: str) -> bool:
    key = key.lower()
    return key not in _PUBLIC_KEYS and any(word in key for word in _SECRET_WORDS)


def redact(value: Any, path: tuple[Any, ...] | list[Any] = ()) -> Any:
    """``value`` with its secret parts replaced by `MASK` (``value`` itself is not changed).

    Args:
        value: A settings value (mapping, list, scalar) as read from YAML, env or arguments.
        path: Where it sits, e.g. a pydantic error's ``loc`` (``("transport", "auth")``).

    Returns:
        The same structure, secrets masked; strings are also passed through `scrub`.
    """
    keys = [str(p).lower() for p in path if isinstance(p, str)]
    last = keys[-1] if keys else ""
    in_secret_section = any(k in _SECRET_SECTIONS for k in keys)
    if isinstance(value, Mapping):
        return {k: redact(v, (*path, k)) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(redact(v, (*path, i)) for i, v in enumerate(value))
    if last in _PUBLIC_KEYS:
        return scrub(value) if isinstance(value, str) else value
    if last and _names_secret(last):
        return MASK
    if in_secret_section and value is not None:
        return MASK  # an unknown key, or the whole section as a raw (unparsed) string
    if isinstance(value, str):
        if _looks_like_secret_text(value):
            return MASK
        return scrub(value)
    return value


def _looks_like_secret_text(text: str) -> bool:
    """Serialized settings (JSON, YAML, ``k=v``) that mention a secret word."""
    lowered = text.lower()
    return any(c in text for c in "{:=") and any(word in lowered for word in _SECRET_WORDS)


def register_secret(secret: str | None) -> None:
    """Remember a secret this process holds, so that `scrub` and `RedactingFilter` hide it."""
    if secret and len(secret) >= _MIN_SCRUB_LEN:
        with _known_lock:
            _known.add(secret)


def scrub(text: str) -> str:
    """``text`` with every remembered secret replaced by `MASK`."""
    if not _known or not text:
        return text
    with _known_lock:
        secrets = sorted(_known, key=len, reverse=True)
    for secret in secrets:
        if secret in text:
            text = text.replace(secret, MASK)
    return text


class RedactingFilter(logging.Filter):
    """A handler filter that scrubs remembered secrets from every record it passes."""

    _formatter = logging.Formatter()

    def filter(self, record: logging.LogRecord) -> bool:
        if not _known:
            return True
        message = record.getMessage()
        clean = scrub(message)
        if clean != message:
            record.msg, record.args = clean, None
        if record.exc_info and not record.exc_text:
            record.exc_text = self._formatter.formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = scrub(record.exc_text)
        if record.stack_info:
            record.stack_info = scrub(record.stack_info)
        return True


def install_log_filter(logger: logging.Logger | None = None) -> None:
    """Put a `RedactingFilter` on every handler of ``logger`` (default: the root logger)."""
    for handler in (logger or logging.getLogger()).handlers:
        if not any(isinstance(f, RedactingFilter) for f in handler.filters):
            handler.addFilter(RedactingFilter())
