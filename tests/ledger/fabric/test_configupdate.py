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
