"""The schema of a replay mapping file (``examples/tiers-shortbag.toml``): keys, types, ranges.

:func:`check_mapping` runs before :func:`uwbledger.io.mapping.parse_mapping` reads the
values: unknown keys are refused with the nearest known one suggested, identifiers are
safe names, numbers finite and bounded, and the role configuration follows
:func:`uwbledger.roles.config.role_config_problem` (the rule the contract applies too).
"""

from __future__ import annotations

from typing import Any

from uwbledger import schema as S
from uwbledger.roles.config import role_config_problem

_NODE = S.table({"id": S.integer(1, 10**6), "owner": S.name(), "body": S.text(200), "fixed": S.boolean(),
                 "height_m": S.number(-100.0, 100.0)}, required=("id",))

MAPPING = S.table({
    "name": S.name(), "description": S.text(4000),
    "recording": S.table({"range_topic": S.text(1000), "mocap_topic": S.text(1000),
                          "time_source": S.literal("header", "receive"),
                          "max_range_age_s": S.number(0.0, 60.0, lo_open=True),
                          "mocap_lag_s": S.either(S.number(-2.0, 2.0), S.literal("estimate"))}),
    "rates": S.table({"loop_hz": S.number(0.0, 1000.0, lo_open=True)}),
    "roles": S.table({"k": S.integer(0, 4096), "always_active": S.array(S.integer(1, 10**6), 0, 4096),
                      "frame_nodes": S.array(S.integer(1, 10**6), 2, 2),
                      "cost": S.text(64), "solver": S.text(64), "hysteresis": S.number(0.0, 1.0)}),
    "estimation": S.table({"range_bias_m": S.either(S.number(-10.0, 10.0), S.either(S.literal("mocap"), S.literal("uwb"))),
                           "range_bias_note": S.text(4000)}),
    "orgs": S.array(S.table({"name": S.name(), "msp_id": S.name()}, required=("name",)), 0, 64),
    "nodes": S.array(_NODE, 0, 4096),
})


def check_mapping(data: Any) -> None:
    """Raise :class:`uwbledger.schema.SchemaError` naming the first field that breaks the schema."""
    top = MAPPING(data, "")
    roles = top.get("roles", {})
    ids = [nd["id"] for nd in top.get("nodes", ())]
    if ids and roles:
        frame = list(roles.get("frame_nodes", ()))
        if frame and frame[0] == frame[1]:
            raise S.SchemaError(f"roles.frame_nodes: must be two different nodes (origin, +x axis), got {frame}")
        unknown = [f for f in frame if f not in ids]
        if unknown:
            raise S.SchemaError(f"roles.frame_nodes: node(s) {unknown} are not in nodes {sorted(set(ids))}")
        default_always = frame or ids[:2]
        problem = role_config_problem(roles.get("k", 4), list(roles.get("always_active", default_always)),
                                      roles.get("cost", "tiers-triangles"), roles.get("solver", "exhaustive"),
                                      roles.get("hysteresis", 0.05), sorted(set(ids)))
        if problem:
            raise S.SchemaError(f"roles.{problem}")
    for what in ("name", "msp_id"):
        values = [o[what] for o in top.get("orgs", ()) if what in o]
        dup = sorted({v for v in values if values.count(v) > 1})
        if dup:
            raise S.SchemaError(f"orgs: {what} {dup[0]!r} is used by two organisations")
