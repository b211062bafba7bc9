"""The add-organisation exchange's input checks: a new organisation's public bundle and the admin
commands that build, sign and submit the update refuse bad input in one line (exit 2) and write
nothing. The exchange on a real network is in ``test_member_cli.py``."""

from __future__ import annotations

import copy
import datetime
import json
from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger.cli import main as cli_main
from uwbledger.ledger.fabric.configupdate import summarize_update
from uwbledger.ledger.fabric.layout import FabricInputError
from uwbledger.ledger.fabric.member import BUNDLE_KIND, check_org_bundle, read_bundle


def _pem_certificate() -> str:
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ca.org7.uwbledger.local")])
    now = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(7).not_valid_before(now).not_valid_after(now + datetime.timedelta(days=365))
            .sign(key, hashes.SHA256()))
    return cert.public_bytes(serialization.Encoding.PEM).decode()


CERT = _pem_certificate()
OU = ("NodeOUs:\n  Enable: true\n  ClientOUIdentifier:\n    Certificate: cacerts/ca.crt\n"
      "    OrganizationalUnitIdentifier: client\n")


def org_bundle() -> dict[str, Any]:
    """An organisation's bundle as ``export`` writes it (the certificate made here)."""
    return {"kind": BUNDLE_KIND, "member": "org", "name": "Org7", "msp_id": "Org7MSP", "fabric_version": "2.5.16",
            "msp": {"cacerts": CERT, "tlscacerts": CERT, "config.yaml": OU},
            "host_override": "peer7.org7.uwbledger.local", "ca": {"endpoint": "10.0.0.7:7054"},
            "peer": {"endpoint": "10.0.0.7:7051", "operations": "10.0.0.7:9443", "anchor": ["10.0.0.7", 7051]}}


def test_a_valid_bundle_gives_its_msp_id_and_anchor_peer(tmp_path: Path) -> None:
    path = tmp_path / "org7.json"
    path.write_text(json.dumps(org_bundle()))
    assert check_org_bundle(read_bundle(path), str(path)) == ("Org7MSP", "10.0.0.7", 7051)


_junk = st.one_of(st.none(), st.booleans(), st.integers(-10, 10**6), st.text(max_size=20),
                  st.lists(st.one_of(st.text(max_size=5), st.integers()), max_size=3),
                  st.dictionaries(st.text(max_size=5), st.text(max_size=5), max_size=2),
                  st.sampled_from(["Org7", "Org7MSP", "10.0.0.7", "-----BEGIN CERTIFICATE-----\nAAAA\n"]))
_FIELDS = [("name",), ("msp_id",), ("member",), ("msp",), ("msp", "cacerts"), ("msp", "tlscacerts"),
           ("msp", "config.yaml"), ("peer",), ("peer", "anchor"), ("peer", "anchor", 0), ("peer", "anchor", 1)]


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_FIELDS), _junk)
def test_any_bundle_field_replaced_by_junk_is_accepted_or_refused_in_one_line(field: tuple, junk: Any) -> None:
    b = copy.deepcopy(org_bundle())
    target = b
    for key in field[:-1]:
        target = target[key]
    target[field[-1]] = junk
    try:
        msp_id, host, port = check_org_bundle(b, "org7.json")
    except FabricInputError as exc:
        msg = str(exc)
        assert msg.startswith("org7.json: ") and "\n" not in msg and len(msg) < 400
    else:  # accepted: what reaches the channel configuration is well formed
        assert isinstance(msp_id, str) and msp_id[0].isalpha() and isinstance(host, str) and 1 <= port <= 65535


def _hostile_bundles(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Bundle files an admin might be handed, each with the refusal it must get."""
    def write(name: str, body: Any) -> Path:
        p = tmp_path / "in" / name
        p.parent.mkdir(exist_ok=True)
        p.write_text(body if isinstance(body, str) else json.dumps(body))
        return p

    b = org_bundle()
    orderer = {**b, "member": "orderer", "name": "orderer4"}
    keyed = copy.deepcopy(b)
    keyed["msp"]["keystore"] = "-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n"
    bad_anchor = copy.deepcopy(b)
    bad_anchor["peer"]["anchor"] = ["10.0.0.7; rm -rf /", 7051]
    bad_cert = copy.deepcopy(b)
    bad_cert["msp"]["cacerts"] = "not a certificate"
    bad_msp = {**b, "msp_id": "Org7MSP\nAdmins: ANY"}
    return {"not JSON": (write("garbage.json", "{not json"), "not a readable bundle"),
            "a list": (write("list.json", [1, 2]), "not a uwbledger Fabric member bundle"),
            "a private key": (write("keyed.json", keyed), "must not carry a private key"),
            "an orderer's": (write("orderer.json", orderer), "is an orderer node's bundle"),
            "an anchor host with a shell command": (write("anchor.json", bad_anchor), "peer.anchor.host"),
            "a certificate that is not": (write("cert.json", bad_cert), "msp.cacerts is not a PEM certificate"),
            "an MSP id with a newline": (write("msp.json", bad_msp), "msp_id must be an MSP id"),
            "a folder": (tmp_path / "in", "no such bundle file"),
            "missing": (tmp_path / "in" / "nothing.json", "no such bundle file")}


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def test_add_org_update_refuses_hostile_bundles_in_one_line_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    cases = _hostile_bundles(tmp_path)
    before = _files(tmp_path)
    for what, (bundle, message) in cases.items():
        out = tmp_path / "exchange" / "add-org7.pb"
        rc = cli_main(["fabric", "add-org-update", "--dir", str(tmp_path / "org1"), "--channel", str(tmp_path / "ch"),
                       "--bundle", str(bundle), "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2, what
        assert err.count("\n") == 1 and message in err and "Traceback" not in err, (what, err)
        assert _files(tmp_path) == before, what


def test_each_update_command_refuses_a_folder_that_is_not_an_organisations(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bundle = tmp_path / "org7.json"
    bundle.write_text(json.dumps(org_bundle()))
    update = tmp_path / "add-org7.pb"
    update.write_bytes(b"\x0a\x02hi")
    existing = tmp_path / "taken.pb"
    existing.write_bytes(b"keep")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for argv, message in (
            (["add-org-update", "--dir", str(tmp_path), "--channel", str(tmp_path), "--bundle", str(bundle),
              "--out", str(tmp_path / "new.pb")], "is not a consortium member's folder"),
            (["add-org-update", "--dir", str(tmp_path), "--channel", str(tmp_path), "--bundle", str(bundle),
              "--out", str(existing)], "taken.pb exists"),
            (["sign-update", "--dir", str(tmp_path), "--update", str(update)], "is not a consortium member's folder"),
            (["submit-update", "--dir", str(tmp_path / "none"), "--channel", str(tmp_path), "--update", str(update)],
             "is not a consortium member's folder")):
        rc = cli_main(["fabric", *argv])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and message in err, (argv[0], err)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


# -- the update envelope as configtxlator decodes it ----------------------------------------


def _group(version: str, **kw: Any) -> dict[str, Any]:
    return {"groups": {}, "mod_policy": "", "policies": {}, "values": {}, "version": version, **kw}


def decoded_update(channel: str = "uwbchannel") -> dict[str, Any]:
    """An envelope adding Org7MSP, shaped as ``compute_update`` and ``proto_decode`` write it."""
    old = {f"Org{i}MSP": _group("0") for i in (1, 2)}
    new = {**copy.deepcopy(old), "Org7MSP": _group("0", mod_policy="Admins", values={"MSP": {"version": "0"}})}
    update = {"channel_id": channel,
              "read_set": _group("0", groups={"Application": _group("1", groups=old)}),
              "write_set": _group("0", groups={"Application": _group("2", groups=new, mod_policy="Admins")})}
    sig = {"signature_header": {"creator": {"mspid": "Org2MSP", "id_bytes": "LS0t"}, "nonce": "AA=="},
           "signature": "MEU="}
    return {"payload": {"header": {"channel_header": {"channel_id": channel, "type": 2}},
                        "data": {"config_update": update, "signatures": [sig]}}}


def test_an_update_adding_one_organisation_reads_as_such() -> None:
    s = summarize_update(decoded_update(), "uwbchannel", "u.pb")
    assert (s.adds, s.signers) == (("Org7MSP",), ("Org2MSP",))
    assert s.line() == "adds Org7MSP to uwbchannel; signed by Org2MSP"


def _app(env: dict[str, Any], side: str) -> dict[str, Any]:
    return env["payload"]["data"]["config_update"][side]["groups"]["Application"]


CHANGES = [
    (lambda e: _app(e, "write_set")["groups"].pop("Org1MSP"), "adds no organisation (or removes one)"),
    (lambda e: _app(e, "write_set")["groups"]["Org1MSP"].update(version="1"), "also changes Org1MSP"),
    (lambda e: _app(e, "write_set")["policies"].update(Admins={"version": "1"}), "also changes Admins"),
    (lambda e: e["payload"]["data"]["config_update"]["write_set"]["values"].update(
        BatchSize={"version": "1"}), "changes more than the channel's organisations"),
    (lambda e: e["payload"]["data"]["config_update"]["write_set"]["groups"].update(Orderer=_group("1")),
     "changes more than the channel's organisations"),
    (lambda e: e["payload"]["header"]["channel_header"].update(type=1), "not a configuration update of channel"),
    (lambda e: e["payload"]["header"]["channel_header"].update(channel_id="other"),
     "not a configuration update of channel"),
    (lambda e: _app(e, "write_set")["groups"].update({"Evil\nMSP": _group("0")}), "not an MSP id"),
    (lambda e: e["payload"]["data"].pop("config_update"), "not a channel configuration update envelope"),
]


@pytest.mark.parametrize("change,message", CHANGES, ids=[m for _, m in CHANGES])
def test_an_update_that_does_anything_else_is_refused_in_one_line(change: Any, message: str) -> None:
    env = decoded_update()
    change(env)
    with pytest.raises(FabricInputError) as ei:
        summarize_update(env, "uwbchannel", "u.pb")
    assert message in str(ei.value) and "\n" not in str(ei.value).replace("Evil\nMSP", "")


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for k, v in enumerate(obj):
            out += _paths(v, (*prefix, k))
    return out


_UPDATE_PATHS = _paths(decoded_update())


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(_UPDATE_PATHS), _junk)
def test_any_part_of_an_update_replaced_by_junk_is_read_or_refused_in_one_line(path: tuple, junk: Any) -> None:
    env = decoded_update()
    target = env
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = junk
    try:
        s = summarize_update(env, "uwbchannel", "u.pb")
    except FabricInputError as exc:
        assert str(exc).startswith("u.pb: ") and len(str(exc)) < 400
        assert "\n" not in str(exc)
    else:
        assert s.adds and all("\n" not in x for x in (*s.adds, *s.signers))
