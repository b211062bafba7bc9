"""The consortium description (TOML): organisations, orderer nodes, channel, policies.

One file describes a Fabric consortium spread over hosts: each organisation's
MSP id, the host (IP address or DNS name) its peer, CA and chaincode servers
listen on and their ports; each orderer node (an etcdraft consenter run by an
orderer organisation of its own) on a host of its own or on a named
organisation's host; the channel and its policies. Every admin holds the same
file. A one-machine network is a consortium whose hosts are all ``127.0.0.1``
(:func:`local_consortium`). Example::

    channel = "uwbchannel"

    [policies]
    endorsement = "MAJORITY"          # ANY | MAJORITY | ALL of the organisations
    lifecycle_endorsement = "MAJORITY"

    [orderer]
    batch_timeout = "5ms"
    max_message_count = 6

    [[orgs]]
    name = "Org1"                     # a DNS label (Org1, acme, ...); MSP id defaults to <name>MSP
    host = "10.0.0.1"
    peer_port = 7051                  # also gossip; +1 chaincode listener, operations_port for /healthz
    ca_port = 7054

    [[orderers]]
    name = "orderer1"                 # a DNS label; MSP id defaults to Orderer<N>MSP (orderer<N>), else <name>MSP
    host = "10.0.0.7"                 # or: org = "Org1" (runs on that organisation's host)
    port = 7050

:func:`parse_consortium` checks everything and raises :class:`ConsortiumError`
with one line naming the field; nothing is started for a bad file.
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .layout import (CHAINCODES, CHANNEL, DEFAULT_BATCH_TIMEOUT, DEFAULT_MAX_MESSAGE_COUNT, MEMBER_NAME_PATTERN,
                     FabricInputError, org_number)

POLICY_RULES = ("ANY", "MAJORITY", "ALL")
_ORG_RE = _ORDERER_RE = re.compile(MEMBER_NAME_PATTERN)
_NUMBERED_ORDERER = re.compile(r"orderer([1-9][0-9]{0,3})")
_NAME_WHAT = "a DNS label (letters, digits, inner '-'; at most 32 characters), e.g. Org3 or acme"
_MSP_RE = re.compile(r"[A-Za-z][A-Za-z0-9.-]{0,63}")
_CHANNEL_RE = re.compile(r"[a-z][a-z0-9.-]{0,48}")
_DNS_RE = re.compile(r"(?=.{1,253}$)([a-zA-Z0-9]([a-zA-Z0-9-]{0,61}[a-zA-Z0-9])?)(\.[a-zA-Z0-9]([a-zA-Z0-9-]{0,61}[a-zA-Z0-9])?)*")
_DURATION_RE = re.compile(r"[1-9][0-9]{0,5}(ms|s)")


class ConsortiumError(FabricInputError):
    """The consortium description is invalid; the one-line message names the field."""


@dataclass(frozen=True)
class OrgSpec:
    """One organisation: its peer, CA and chaincode servers, all on ``host``."""

    name: str  #: "Org3"
    msp_id: str
    host: str  #: IP address or DNS name its listeners bind and its certificates name
    peer_port: int
    peer_chaincode_port: int
    peer_operations_port: int
    ca_port: int
    ca_operations_port: int
    chaincode_port: int  #: first of len(CHAINCODES) consecutive ports (pathtracking, roleallocation, trust)

    @property
    def index(self) -> int:
        """``N`` of ``Org<N>`` (the one-machine network's numbering); other names have none."""
        n = org_number(self.name)
        if n is None:
            raise ConsortiumError(f"organisation {self.name!r} has no number (it is not named Org<N>)")
        return n

    @property
    def peer_endpoint(self) -> str:
        return f"{self.host}:{self.peer_port}"

    def chaincode_endpoint(self, k: int) -> str:
        return f"{self.host}:{self.chaincode_port + k}"


@dataclass(frozen=True)
class OrdererSpec:
    """One etcdraft consenter, run by an orderer organisation of its own (its CA on the same host)."""

    name: str  #: "orderer2"
    msp_id: str
    host: str
    port: int  #: clients, peers and Raft traffic (TLS)
    admin_port: int  #: channel participation API (mutual TLS)
    operations_port: int  #: /healthz and Prometheus metrics
    ca_port: int
    ca_operations_port: int
    org: str | None = None  #: the organisation whose host it shares, if any

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def admin_endpoint(self) -> str:
        return f"{self.host}:{self.admin_port}"


@dataclass(frozen=True)
class Consortium:
    """A validated consortium description."""

    channel: str
    orgs: tuple[OrgSpec, ...]
    orderers: tuple[OrdererSpec, ...]
    endorsement: str  #: "MAJORITY" (ImplicitMeta over the organisations' Endorsement policies)
    lifecycle_endorsement: str
    batch_timeout: str
    max_message_count: int

    def org(self, name: str) -> OrgSpec:
        for o in self.orgs:
            if o.name == name:
                return o
        raise ConsortiumError(f"no organisation {name!r} in the consortium (have {', '.join(o.name for o in self.orgs)})")

    def orderer(self, name: str) -> OrdererSpec:
        for o in self.orderers:
            if o.name == name:
                return o
        raise ConsortiumError(f"no orderer {name!r} in the consortium (have {', '.join(o.name for o in self.orderers)})")

    def to_toml(self) -> str:
        """The description as TOML (every field explicit; :func:`parse_consortium` reads it back equal)."""
        lines = [f'channel = "{self.channel}"', "", "[policies]", f'endorsement = "{self.endorsement}"',
                 f'lifecycle_endorsement = "{self.lifecycle_endorsement}"', "", "[orderer]",
                 f'batch_timeout = "{self.batch_timeout}"', f"max_message_count = {self.max_message_count}"]
        for o in self.orgs:
            lines += ["", "[[orgs]]", f'name = "{o.name}"', f'msp_id = "{o.msp_id}"', f'host = "{o.host}"',
                      f"peer_port = {o.peer_port}", f"peer_chaincode_port = {o.peer_chaincode_port}",
                      f"peer_operations_port = {o.peer_operations_port}", f"ca_port = {o.ca_port}",
                      f"ca_operations_port = {o.ca_operations_port}", f"chaincode_port = {o.chaincode_port}"]
        for n in self.orderers:
            lines += ["", "[[orderers]]", f'name = "{n.name}"', f'msp_id = "{n.msp_id}"']
            lines += [f'org = "{n.org}"'] if n.org else [f'host = "{n.host}"']
            lines += [f"port = {n.port}", f"admin_port = {n.admin_port}", f"operations_port = {n.operations_port}",
                      f"ca_port = {n.ca_port}", f"ca_operations_port = {n.ca_operations_port}"]
        return "\n".join(lines) + "\n"


# -- parsing ------------------------------------------------------------------------------


def _table(raw: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, Mapping):
        raise ConsortiumError(f"{where}{key}: must be a table")
    return value


def _known(raw: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise ConsortiumError(f"{where}{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")


def _str(raw: Mapping[str, Any], key: str, where: str, pattern: re.Pattern[str], what: str,
         default: str | None = None) -> str:
    value = raw.get(key, default)
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise ConsortiumError(f"{where}{key}: must be {what}, not {value!r}")
    return value


def _port(raw: Mapping[str, Any], key: str, where: str, default: int) -> int:
    value = raw.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
        raise ConsortiumError(f"{where}{key}: must be a TCP port (integer 1..65535), not {value!r}")
    return value


def _host(raw: Mapping[str, Any], key: str, where: str) -> str:
    value = raw.get(key)
    if isinstance(value, str):
        try:
            addr = ipaddress.ip_address(value)
        except ValueError:
            if _DNS_RE.fullmatch(value) and not value.replace(".", "").isdigit():
                return value
        else:
            if not (addr.is_unspecified or addr.is_multicast):
                return str(addr)
    raise ConsortiumError(f"{where}{key}: must be a host's IP address or DNS name, not {value!r}")


_ORG_KEYS = {"name", "msp_id", "host", "peer_port", "peer_chaincode_port", "peer_operations_port", "ca_port",
             "ca_operations_port", "chaincode_port"}
_ORDERER_KEYS = {"name", "msp_id", "host", "org", "port", "admin_port", "operations_port", "ca_port",
                 "ca_operations_port"}


def _org(raw: Any, k: int) -> OrgSpec:
    where = f"orgs[{k}]."
    if not isinstance(raw, Mapping):
        raise ConsortiumError(f"orgs[{k}]: must be a table ([[orgs]])")
    _known(raw, _ORG_KEYS, where)
    name = _str(raw, "name", where, _ORG_RE, _NAME_WHAT)
    peer = _port(raw, "peer_port", where, 7051)
    return OrgSpec(
        name=name, msp_id=_str(raw, "msp_id", where, _MSP_RE, "an MSP id (letters, digits, '.', '-')", f"{name}MSP"),
        host=_host(raw, "host", where), peer_port=peer,
        peer_chaincode_port=_port(raw, "peer_chaincode_port", where, min(peer + 1, 65535)),
        peer_operations_port=_port(raw, "peer_operations_port", where, 9443),
        ca_port=_port(raw, "ca_port", where, 7054), ca_operations_port=_port(raw, "ca_operations_port", where, 9444),
        chaincode_port=_port(raw, "chaincode_port", where, 9999 - len(CHAINCODES)),
    )


def _orderer(raw: Any, k: int, orgs: Mapping[str, OrgSpec]) -> OrdererSpec:
    where = f"orderers[{k}]."
    if not isinstance(raw, Mapping):
        raise ConsortiumError(f"orderers[{k}]: must be a table ([[orderers]])")
    _known(raw, _ORDERER_KEYS, where)
    name = _str(raw, "name", where, _ORDERER_RE, _NAME_WHAT)
    org = raw.get("org")
    if ("host" in raw) == (org is not None):
        raise ConsortiumError(f"{where}host: give exactly one of 'host' (a host of its own) or 'org' "
                              "(an organisation's host)")
    if org is not None:
        if not isinstance(org, str) or org not in orgs:
            raise ConsortiumError(f"{where}org: no organisation {org!r} (have {', '.join(orgs) or 'none'})")
        host = orgs[org].host
    else:
        host = _host(raw, "host", where)
    return OrdererSpec(
        name=name, msp_id=_str(raw, "msp_id", where, _MSP_RE, "an MSP id (letters, digits, '.', '-')",
                               f"Orderer{name[7:]}MSP" if _NUMBERED_ORDERER.fullmatch(name) else f"{name}MSP"),
        host=host, port=_port(raw, "port", where, 7050), admin_port=_port(raw, "admin_port", where, 7053),
        operations_port=_port(raw, "operations_port", where, 8443), ca_port=_port(raw, "ca_port", where, 7055),
        ca_operations_port=_port(raw, "ca_operations_port", where, 8444), org=org,
    )


def _listeners(c: Consortium) -> None:
    """No two listeners share a host and port; names and MSP ids are unique."""
    seen: dict[tuple[str, int], str] = {}
    entries: list[tuple[str, str, int]] = []
    for k, o in enumerate(c.orgs):
        w = f"orgs[{k}]."
        entries += [(w + "peer_port", o.host, o.peer_port), (w + "peer_chaincode_port", o.host, o.peer_chaincode_port),
                    (w + "peer_operations_port", o.host, o.peer_operations_port), (w + "ca_port", o.host, o.ca_port),
                    (w + "ca_operations_port", o.host, o.ca_operations_port)]
        entries += [(w + f"chaincode_port (+{j})", o.host, o.chaincode_port + j) for j in range(len(CHAINCODES))]
    for k, n in enumerate(c.orderers):
        w = f"orderers[{k}]."
        entries += [(w + "port", n.host, n.port), (w + "admin_port", n.host, n.admin_port),
                    (w + "operations_port", n.host, n.operations_port), (w + "ca_port", n.host, n.ca_port),
                    (w + "ca_operations_port", n.host, n.ca_operations_port)]
    for field_name, host, port in entries:
        if port > 65535:
            raise ConsortiumError(f"{field_name}: port {port} is above 65535")
        if (host, port) in seen:
            raise ConsortiumError(f"{field_name}: {host}:{port} is already taken by {seen[(host, port)]}")
        seen[(host, port)] = field_name
    for kind, names in (("organisation name", [o.name for o in c.orgs]),
                        ("orderer name", [n.name for n in c.orderers]),
                        # a name is its member's domain, CA and folder: unique among all members, whatever the case
                        ("member name (compared without case)", [x.name.lower() for x in (*c.orgs, *c.orderers)]),
                        ("MSP id", [o.msp_id for o in c.orgs] + [n.msp_id for n in c.orderers])):
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise ConsortiumError(f"{kind} {dup[0]!r} appears more than once")


def parse_consortium(raw: Mapping[str, Any]) -> Consortium:
    """Validate a consortium description (the parsed TOML document)."""
    if not isinstance(raw, Mapping):
        raise ConsortiumError("the consortium description must be a TOML table")
    _known(raw, {"channel", "policies", "orderer", "orgs", "orderers"}, "")
    channel = _str(raw, "channel", "", _CHANNEL_RE, "a channel name (lower case letters, digits, '.', '-')", CHANNEL)
    pol = _table(raw, "policies", "")
    _known(pol, {"endorsement", "lifecycle_endorsement"}, "policies.")
    rule_re = re.compile("|".join(POLICY_RULES))
    endorsement = _str(pol, "endorsement", "policies.", rule_re, "one of ANY, MAJORITY, ALL", "MAJORITY")
    lifecycle = _str(pol, "lifecycle_endorsement", "policies.", rule_re, "one of ANY, MAJORITY, ALL", "MAJORITY")
    ordc = _table(raw, "orderer", "")
    _known(ordc, {"batch_timeout", "max_message_count"}, "orderer.")
    batch_timeout = _str(ordc, "batch_timeout", "orderer.", _DURATION_RE, "a duration such as '5ms' or '2s'",
                         DEFAULT_BATCH_TIMEOUT)
    mmc = ordc.get("max_message_count", DEFAULT_MAX_MESSAGE_COUNT)
    if isinstance(mmc, bool) or not isinstance(mmc, int) or not 1 <= mmc <= 10000:
        raise ConsortiumError(f"orderer.max_message_count: must be an integer 1..10000, not {mmc!r}")
    raw_orgs, raw_orderers = raw.get("orgs"), raw.get("orderers")
    if not isinstance(raw_orgs, list) or not raw_orgs:
        raise ConsortiumError("orgs: at least one organisation ([[orgs]]) is needed")
    if not isinstance(raw_orderers, list) or not raw_orderers:
        raise ConsortiumError("orderers: at least one orderer node ([[orderers]]) is needed")
    orgs = tuple(_org(o, k) for k, o in enumerate(raw_orgs))
    by_name = {o.name: o for o in orgs}
    orderers = tuple(_orderer(n, k, by_name) for k, n in enumerate(raw_orderers))
    c = Consortium(channel, orgs, orderers, endorsement, lifecycle, batch_timeout, mmc)
    _listeners(c)
    return c


def load_consortium(path: str | Path) -> Consortium:
    """Read and validate a consortium TOML file (one-line :class:`ConsortiumError` on any problem)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConsortiumError(f"{p}: cannot read: {exc}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConsortiumError(f"{p}: not valid TOML: {exc}") from None
    try:
        return parse_consortium(raw)
    except ConsortiumError as exc:
        raise ConsortiumError(f"{p}: {exc}") from None


def local_consortium(hosts: Mapping[str, str] | None = None, *, n_orgs: int = 6, n_orderers: int = 3,
                     port_base: int = 7000, orderer_hosts: Mapping[str, str] | None = None) -> Consortium:
    """A consortium of ``n_orgs`` organisations and ``n_orderers`` orderer nodes.

    ``hosts`` maps ``Org<N>`` to its host and ``orderer_hosts`` ``orderer<N>`` to its host (a
    network-namespace test bed, one address each); missing hosts are ``127.0.0.1`` with ports
    kept apart by 100 per member from ``port_base`` (the one-machine layout: organisation N at
    ``port_base + 100 N + 51..62``, orderer M at ``port_base + 100 (n_orgs + M) + 43..55``).
    """
    hosts, orderer_hosts = dict(hosts or {}), dict(orderer_hosts or {})
    raw: dict[str, Any] = {"channel": CHANNEL, "orgs": [], "orderers": []}
    for i in range(1, n_orgs + 1):
        name = f"Org{i}"
        off = 0 if name in hosts else 100 * i
        raw["orgs"].append({
            "name": name, "host": hosts.get(name, "127.0.0.1"), "peer_port": port_base + 51 + off,
            "peer_operations_port": port_base + 53 + off, "ca_port": port_base + 54 + off,
            "ca_operations_port": port_base + 55 + off, "chaincode_port": port_base + 60 + off})
    for j in range(1, n_orderers + 1):
        name = f"orderer{j}"
        off = 0 if name in orderer_hosts else 100 * (n_orgs + j)
        raw["orderers"].append({
            "name": name, "host": orderer_hosts.get(name, "127.0.0.1"), "port": port_base + 50 + off,
            "admin_port": port_base + 53 + off, "operations_port": port_base + 43 + off,
            "ca_port": port_base + 54 + off, "ca_operations_port": port_base + 55 + off})
    return parse_consortium(raw)
