"""Whether a stored field bank fits the settings it is loaded into (``FieldBank``)."""

from __future__ import annotations

from ngm_service.core.errors import IncompatibleState


def check_shapes(want: dict[str, tuple[int, ...]], levels: int, d: dict) -> None:
    """Refuse a stored bank whose per-field tensors have other shapes than ``want``.

    Raises:
        IncompatibleState: Naming each tensor, its stored shape and the settings' shape.
    """
    want = {**want, "shift": (levels, 3)}
    got = {k: tuple(v.shape[1:]) for k, v in d["params"].items()}
    got["shift"] = tuple(d["shift"].shape[1:])
    bad = {k: (got.get(k), w) for k, w in want.items() if got.get(k) != w}
    if bad:
        detail = ", ".join(f"{k} {g} (settings: {w})" for k, (g, w) in bad.items())
        raise IncompatibleState(
            f"stored map has other field shapes: {detail}; map.encoding (levels, "
            "features_per_level, log2_table_size) and map.hidden_dim must match the "
            "settings it was written with (or use another data dir)"
        )


def check_prior(has_prior: bool, d: dict) -> None:
    """Refuse a stored bank written with the prior switched the other way.

    Raises:
        IncompatibleState: The stored and the configured ``map.prior.enabled`` differ.
    """
    stored = d.get("prior") is not None
    if stored != has_prior:
        raise IncompatibleState(
            f"stored map was written with map.prior.enabled={stored}, the settings say "
            f"{has_prior}: with the prior the networks hold only a residual, so "
            "the two cannot be mixed (set map.prior.enabled as it was, or use another data dir)"
        )
