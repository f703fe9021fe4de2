"""Roles per map, enforced by Zenoh access control on the router (docs/deployment.md, "Roles").

Every identity is a usrpwd user name or a TLS client certificate's common name. The router
denies whatever no rule allows, so:

- **reader**: SDF / mesh / render queries, status, map events, the service's tokens;
- **writer**: a reader that may also send keyframes, graph updates, frame poses and declare
  its writer token;
- **admin**: a writer that may also save and reset the map;
- **service**: only needed on an external router (service in client mode): the service's own
  identity, the only one that may declare the map's queryables, publish its events and declare
  its ``alive`` / ``svc`` tokens. The embedded router's own session is local and not filtered.

Nobody else may declare a queryable, publish events or a service token under ``ngm/<m>/**``,
so an impostor never receives a client's query.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from ngm_schemas import MapKeys


class RoleMembers(BaseModel):
    """Who holds one role."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    users: list[str] = Field(default=[], max_length=1000)
    """usrpwd user names (``transport.auth.dictionary_file`` holds their passwords)."""
    cert_common_names: list[str] = Field(default=[], max_length=1000)
    """Common names of TLS client certificates (mutual TLS)."""


class AccessConfig(BaseModel):
    """Roles of one map; with it the router denies everything no role allows."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    readers: RoleMembers = RoleMembers()
    """May query (sdf, mesh, render, status) and receive map events."""
    writers: RoleMembers = RoleMembers()
    """Readers that may also send keyframes, graph updates and frame poses."""
    admins: RoleMembers = RoleMembers()
    """Writers that may also save and reset the map."""
    services: RoleMembers = RoleMembers()
    """The service's own identity on an external router (``ngm-service acl`` prints the
    router's block); unused by the embedded router."""


def _rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    }


def _rules(keys: MapKeys) -> dict[str, list[dict[str, Any]]]:
    """Rules by role: what its members may send (ingress) and receive (egress)."""
    read = [f"{keys.prefix}/query/**", keys.status, keys.events, keys.alive, keys.services]
    write = [keys.keyframe, keys.graph]
    admin = [f"{keys.prefix}/admin/**"]
    listen = ["query", "liveliness_query", "declare_liveliness_subscriber", "declare_subscriber"]
    answers = ["reply", "put", "liveliness_token"]
    serve = ["declare_queryable", "reply", "put", "liveliness_token"]
    every = [f"{keys.prefix}/**"]
    return {
        "readers": [_rule("ngm-read-in", "ingress", listen, read),
                    _rule("ngm-read-out", "egress", answers, read)],
        "writers": [_rule("ngm-write-in", "ingress", ["query"], write),
                    _rule("ngm-write-frame", "ingress", ["put", "liveliness_token"],
                          [keys.frame, keys.writers]),
                    _rule("ngm-write-out", "egress", ["reply"], write)],
        "admins": [_rule("ngm-admin-in", "ingress", ["query"], admin),
                   _rule("ngm-admin-out", "egress", ["reply"], admin)],
        "services": [_rule("ngm-serve-in", "ingress", serve, every),
                     _rule("ngm-serve-out", "egress",
                           ["query", "put", "declare_liveliness_subscriber", "liveliness_token"],
                           every)],
    }  # fmt: skip


_INHERITS = {
    "readers": ("readers", "writers", "admins"),
    "writers": ("writers", "admins"),
    "admins": ("admins",),
    "services": ("services",),
}
"""Which roles' members each role's rules apply to (a writer reads, an admin writes)."""


def acl_settings(keys: MapKeys, access: AccessConfig) -> dict[str, Any]:
    """The ``access_control`` block of a router serving ``keys``' map with these roles.

    Args:
        keys: The map's keys.
        access: The roles.

    Returns:
        ``{"access_control": {...}}``: deny by default, one policy per role and kind of
        identity that has members.
    """
    rules = _rules(keys)
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, members_of in _INHERITS.items():
        for kind in ("users", "cert_common_names"):
            names = sorted({n for r in members_of for n in getattr(getattr(access, r), kind)})
            if not names:
                continue
            subject_id = f"ngm-{role}-{kind}"
            field = "usernames" if kind == "users" else "cert_common_names"
            subjects.append({"id": subject_id, field: names})
            policies.append({"rules": [r["id"] for r in rules[role]], "subjects": [subject_id]})
    return {
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [rule for role_rules in rules.values() for rule in role_rules],
            "subjects": subjects,
            "policies": policies,
        }
    }
