"""The consortium description (TOML): what a valid one reads back as, and one clear line for bad input."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.ledger.fabric.consortium import (ConsortiumError, load_consortium, local_consortium,
                                                parse_consortium)

EXAMPLE = """
channel = "uwbchannel"
[policies]
endorsement = "MAJORITY"
[[orgs]]
name = "Org1"
host = "10.0.0.1"
[[orgs]]
name = "Org2"
host = "peer.org2.example.com"
ca_port = 8054
[[orderers]]
name = "orderer1"
host = "10.0.0.7"
[[orderers]]
name = "orderer2"
org = "Org1"
port = 7150
admin_port = 7153
operations_port = 8543
ca_port = 7155
ca_operations_port = 8544
"""


def test_example_reads_with_defaults_and_an_orderer_on_an_organisations_host() -> None:
    c = parse_consortium(tomllib.loads(EXAMPLE))
    assert [o.msp_id for o in c.orgs] == ["Org1MSP", "Org2MSP"]
    assert c.org("Org1").peer_endpoint == "10.0.0.1:7051" and c.org("Org2").ca_port == 8054
    assert c.orderer("orderer2").host == "10.0.0.1" and c.orderer("orderer2").org == "Org1"
    assert c.orderer("orderer1").msp_id == "Orderer1MSP" and c.orderer("orderer1").endpoint == "10.0.0.7:7050"
    assert (c.endorsement, c.lifecycle_endorsement, c.batch_timeout, c.max_message_count) == ("MAJORITY", "MAJORITY",
                                                                                               "5ms", 6)
    assert parse_consortium(tomllib.loads(c.to_toml())) == c


def test_members_may_have_names_of_their_own() -> None:
    raw = tomllib.loads(EXAMPLE)
    raw["orgs"][0]["name"], raw["orgs"][1]["name"] = "acme", "Fleet-Ops2"
    raw["orderers"][0]["name"] = "ord-east"
    raw["orderers"][1]["org"] = "acme"
    c = parse_consortium(raw)
    assert [o.msp_id for o in c.orgs] == ["acmeMSP", "Fleet-Ops2MSP"]
    assert c.orderer("ord-east").msp_id == "ord-eastMSP" and c.orderer("orderer2").msp_id == "Orderer2MSP"
    assert parse_consortium(tomllib.loads(c.to_toml())) == c
    with pytest.raises(ConsortiumError, match="has no number"):
        c.org("acme").index


def test_one_machine_layout_is_a_consortium_on_127_0_0_1() -> None:
    c = local_consortium(n_orgs=6, n_orderers=3, port_base=20000)
    assert {o.host for o in c.orgs} | {n.host for n in c.orderers} == {"127.0.0.1"}
    assert len({o.peer_port for o in c.orgs}) == 6
    assert parse_consortium(tomllib.loads(c.to_toml())) == c


BAD = [
    (lambda r: r["orgs"][1].update(host="10.0.0.1", peer_port=7051, ca_port=7054),
     "orgs[1].peer_port: 10.0.0.1:7051 is already taken by orgs[0].peer_port"),
    (lambda r: r["orderers"][1].update(host="10.0.0.9"), "orderers[1].host: give exactly one of 'host'"),
    (lambda r: r["orderers"][1].update(org="Org9"), "orderers[1].org: no organisation 'Org9'"),
    (lambda r: r["orderers"][1].update(org=["Org1"]), "orderers[1].org: no organisation ['Org1']"),
    (lambda r: r["orgs"][0].update(name="Acme_1"), "orgs[0].name: must be a DNS label"),
    (lambda r: r["orgs"][0].update(name="acme-"), "orgs[0].name: must be a DNS label"),
    (lambda r: r["orgs"][0].update(name="../org1"), "orgs[0].name: must be a DNS label"),
    (lambda r: r["orgs"][0].update(name="a" * 33), "orgs[0].name: must be a DNS label"),
    (lambda r: r["orderers"][0].update(name="orderer 1"), "orderers[0].name: must be a DNS label"),
    (lambda r: r["orgs"][1].update(name="ORG1"), "member name (compared without case) 'org1' appears more than once"),
    (lambda r: r["orderers"][0].update(name="org2"),
     "member name (compared without case) 'org2' appears more than once"),
    (lambda r: r["orgs"][0].update(peer_port=70000), "orgs[0].peer_port: must be a TCP port"),
    (lambda r: r["orgs"][0].update(peer_port=True), "orgs[0].peer_port: must be a TCP port"),
    (lambda r: r["orgs"][0].update(host="0.0.0.0"), "orgs[0].host: must be a host's IP address or DNS name"),
    (lambda r: r["orgs"][0].update(host="10.0.0"), "orgs[0].host: must be a host's IP address or DNS name"),
    (lambda r: r["orgs"][0].update(colour="red"), "orgs[0].colour: unknown key"),
    (lambda r: r["orgs"][1].update(msp_id="Org1MSP"), "MSP id 'Org1MSP' appears more than once"),
    (lambda r: r["orgs"][1].update(name="Org1"), "organisation name 'Org1' appears more than once"),
    (lambda r: r["policies"].update(endorsement="SOME"), "policies.endorsement: must be one of ANY, MAJORITY, ALL"),
    (lambda r: r.update(channel="Bad Channel"), "channel: must be a channel name"),
    (lambda r: r.update(orderers=[]), "orderers: at least one orderer node"),
    (lambda r: r.pop("orgs"), "orgs: at least one organisation"),
    (lambda r: r.update(orderer={"batch_timeout": "soon"}), "orderer.batch_timeout: must be a duration"),
    (lambda r: r.update(orderer={"max_message_count": 0}), "orderer.max_message_count: must be an integer"),
]


@pytest.mark.parametrize("mutate,message", BAD, ids=[m for _, m in BAD])
def test_bad_input_is_one_line_naming_the_field(mutate: Any, message: str) -> None:
    raw = tomllib.loads(EXAMPLE)
    mutate(raw)
    with pytest.raises(ConsortiumError) as ei:
        parse_consortium(raw)
    assert message in str(ei.value) and "\n" not in str(ei.value)


def test_file_errors_are_one_line_with_the_path(tmp_path: Path) -> None:
    bad = tmp_path / "c.toml"
    bad.write_text("channel = [\n")
    with pytest.raises(ConsortiumError, match=r"c\.toml: not valid TOML") as ei:
        load_consortium(bad)
    assert "\n" not in str(ei.value)
    with pytest.raises(ConsortiumError, match="cannot read"):
        load_consortium(tmp_path / "missing.toml")
    bad.write_text(EXAMPLE.replace('name = "Org2"', 'name = "Org2"\npeer_port = "x"'))
    with pytest.raises(ConsortiumError, match=r"c\.toml: orgs\[1\]\.peer_port"):
        load_consortium(bad)


_hosts = st.one_of(st.ip_addresses(v=4).filter(lambda a: not (a.is_multicast or a.is_unspecified)).map(str),
                   st.sampled_from(["peer.example.com", "org-a.example", "localhost"]))


@st.composite
def consortia(draw: Any) -> dict[str, Any]:
    n_orgs = draw(st.integers(1, 7))
    n_ord = draw(st.integers(1, 4))
    orgs = [{"name": f"Org{i}", "host": draw(_hosts), "peer_port": 1000 + 100 * i, "ca_port": 1054 + 100 * i,
             "peer_operations_port": 1053 + 100 * i, "ca_operations_port": 1055 + 100 * i,
             "chaincode_port": 1060 + 100 * i} for i in range(1, n_orgs + 1)]
    orderers = []
    for j in range(1, n_ord + 1):
        o = {"name": f"orderer{j}", "port": 5000 + 100 * j, "admin_port": 5001 + 100 * j,
             "operations_port": 5002 + 100 * j, "ca_port": 5003 + 100 * j, "ca_operations_port": 5004 + 100 * j}
        if draw(st.booleans()):
            o["org"] = f"Org{draw(st.integers(1, n_orgs))}"
        else:
            o["host"] = draw(_hosts)
        orderers.append(o)
    return {"channel": draw(st.sampled_from(["uwbchannel", "c1", "fleet.ops-2"])),
            "policies": {"endorsement": draw(st.sampled_from(["ANY", "MAJORITY", "ALL"]))},
            "orgs": orgs, "orderers": orderers}


@settings(max_examples=150, deadline=None)
@given(consortia())
def test_any_valid_description_reads_back_equal_through_its_toml(raw: dict[str, Any]) -> None:
    c = parse_consortium(raw)
    assert [o.name for o in c.orgs] == [o["name"] for o in raw["orgs"]]
    for spec, o in zip(c.orderers, raw["orderers"]):
        assert spec.host == (c.org(o["org"]).host if "org" in o else o["host"])
    assert parse_consortium(tomllib.loads(c.to_toml())) == c


_junk = st.one_of(st.none(), st.booleans(), st.integers(-10, 10**6), st.floats(allow_nan=True),
                  st.text(max_size=12), st.lists(st.integers(), max_size=2), st.dictionaries(st.text(max_size=3),
                                                                                             st.integers(), max_size=2))


@settings(max_examples=300, deadline=None)
@given(consortia(), st.data())
def test_any_field_replaced_by_junk_is_accepted_or_refused_in_one_line(raw: dict[str, Any], data: Any) -> None:
    raw = copy.deepcopy(raw)
    where = data.draw(st.sampled_from(["top", "org", "orderer", "policies"]))
    target = {"top": raw, "policies": raw["policies"], "org": data.draw(st.sampled_from(raw["orgs"])),
              "orderer": data.draw(st.sampled_from(raw["orderers"]))}[where]
    key = data.draw(st.sampled_from(sorted(target) + ["unknown_key"]))
    target[key] = data.draw(_junk)
    try:
        c = parse_consortium(raw)
    except ConsortiumError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and len(msg) < 400
    else:
        assert parse_consortium(tomllib.loads(c.to_toml())) == c
