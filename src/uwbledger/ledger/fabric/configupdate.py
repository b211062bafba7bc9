"""Channel configuration updates with Fabric's own tools, and a new organisation joining a running channel.

A configuration update is made the way Fabric documents it: fetch the channel's latest
configuration block from the orderer (``peer channel fetch config``), decode it
(``configtxlator proto_decode``), change the JSON, encode both versions and let
``configtxlator compute_update`` derive the ``ConfigUpdate`` (only what changed, with the
read set and versions the orderer checks), wrap it in an envelope, collect the admins'
signatures (``peer channel signconfigtx``, each as its own organisation's admin) and submit
it (``peer channel update``, which adds the submitter's signature). configtxlator rather than
the Python protos: computing an update is configtxlator's job (versions, read set, mod
policies), and doing it by hand would re-implement it.

:func:`add_organisation` is the whole join of a new organisation (one-machine network):
its admin starts its CA and enrolls its identities (its key material stays in its own
folder); its definition (MSP with NodeOUs, policies, anchor peer) comes from
``configtxgen -printOrg``; the update adding it to the Application group is signed by
the admins of a majority of the existing organisations (``/Channel/Application/Admins`` is
``MAJORITY Admins``) and submitted; its peer starts, joins from the genesis block (and
replays every block since), gets the chaincodes installed and approves them for its
organisation at the committed sequence; ``network.json`` gains the organisation.
:func:`add_member_org` is the same join on a consortium (:mod:`.member` folders, one host per
member): the definition from the new organisation's public bundle, each signature made in the
signing admin's own folder and host.
"""

from __future__ import annotations

import copy
import json
import secrets
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from .admin import Admin, admin_for
from .config import core_yaml
from .consortium import _MSP_RE
from .enrollment import CaOrg, ca_server_spec, enroll_org
from .info import NetworkInfo, load_network
from .layout import (CHAINCODE_SEQUENCE, CHAINCODE_VERSION, CHANNEL, FABRIC_LOGGING_SPEC, FabricInputError,
                     FabricNetworkError, identity_dict, input_file, state_dir, write_json)
from .processes import ProcessSpec, launch, read_specs, write_specs

#: ``common.HeaderType.CONFIG_UPDATE``
CONFIG_UPDATE = 2
_RETRY = ("SERVICE_UNAVAILABLE", "connection refused", "Unavailable", "no Raft leader")


@dataclass(frozen=True)
class AdminCLI:
    """One organisation's admin at the command line: Fabric's tools (logged by ``admin``), the
    peer CLI's environment of that admin (its MSP, its peer) and the orderer it talks to."""

    admin: Admin
    env: dict[str, str]
    orderer_args: tuple[str, ...]

    def peer(self, *args: str, **kw: Any) -> str:
        return self.admin.run([str(self.admin.inst.binary("peer")), *args], env=self.env, **kw)

    def tool(self, name: str, *args: str) -> str:
        return self.admin.run([str(self.admin.inst.binary(name)), *args])


def one_machine_cli(directory: Path | None, i: int) -> AdminCLI:
    """Organisation ``i``'s admin on the one-machine network in ``directory``."""
    admin = admin_for(directory)
    return AdminCLI(admin, admin.peer_env(i), tuple(admin.orderer_args))


def member_cli(member_dir: Path, channel_dir: Path, fabric_home: Path | None = None) -> AdminCLI:
    """The admin of the consortium member in ``member_dir`` (its own folder, tools run in its host),
    talking to the channel's first orderer node."""
    from .install import installed
    from .member import open_channel, open_member, peer_env

    m, ch = open_member(member_dir), open_channel(channel_dir)
    first = ch.orderers()[0]
    return AdminCLI(m.admin(installed(fabric_home)), peer_env(m),
                    ("-o", first["orderer"]["endpoint"], "--tls", "--cafile", str(ch.orderer_tls_ca(first["name"]))))


def fetch_config(cli: AdminCLI, work: Path) -> dict[str, Any]:
    """The channel's current configuration (``common.Config`` as JSON), fetched by ``cli``'s admin."""
    work.mkdir(parents=True, exist_ok=True)
    block = work / "config_block.pb"
    cli.peer("channel", "fetch", "config", str(block), "-c", CHANNEL, *cli.orderer_args, retries=10, retry_on=_RETRY)
    cli.tool("configtxlator", "proto_decode", "--input", str(block), "--type", "common.Block",
             "--output", str(work / "config_block.json"))
    return json.loads((work / "config_block.json").read_text())["data"]["data"][0]["payload"]["data"]["config"]


def update_envelope(cli: AdminCLI, original: dict[str, Any], updated: dict[str, Any], work: Path) -> Path:
    """``configtxlator compute_update`` of ``original`` -> ``updated``, in an envelope to sign (file)."""
    for name, cfg in (("original", original), ("updated", updated)):
        (work / f"{name}.json").write_text(json.dumps(cfg))
        cli.tool("configtxlator", "proto_encode", "--input", str(work / f"{name}.json"), "--type", "common.Config",
                 "--output", str(work / f"{name}.pb"))
    cli.tool("configtxlator", "compute_update", "--channel_id", CHANNEL, "--original", str(work / "original.pb"),
             "--updated", str(work / "updated.pb"), "--output", str(work / "update.pb"))
    cli.tool("configtxlator", "proto_decode", "--input", str(work / "update.pb"), "--type", "common.ConfigUpdate",
             "--output", str(work / "update.json"))
    envelope = {"payload": {"header": {"channel_header": {"channel_id": CHANNEL, "type": CONFIG_UPDATE}},
                            "data": {"config_update": json.loads((work / "update.json").read_text())}}}
    (work / "update_envelope.json").write_text(json.dumps(envelope))
    out = work / "update_envelope.pb"
    cli.tool("configtxlator", "proto_encode", "--input", str(work / "update_envelope.json"),
             "--type", "common.Envelope", "--output", str(out))
    return out


def sign_update(cli: AdminCLI, envelope: Path) -> None:
    """Add ``cli``'s admin signature to the update envelope (in place)."""
    cli.peer("channel", "signconfigtx", "-f", str(envelope))


def submit_update(cli: AdminCLI, envelope: Path) -> None:
    """Sign as ``cli``'s admin and submit the update to the orderer; raises if the channel refuses it."""
    cli.peer("channel", "update", "-f", str(envelope), "-c", CHANNEL, *cli.orderer_args)


def org_definition(cli: AdminCLI, msp_id: str, msp_dir: Path, anchor: tuple[str, int], work: Path) -> dict[str, Any]:
    """An organisation's configuration group (MSP with NodeOUs, policies, anchor peer) from
    ``configtxgen -printOrg``, given its MSP folder (public certificates only) and anchor peer."""
    m = msp_id
    sig = lambda rule: {"Type": "Signature", "Rule": rule}  # noqa: E731
    org = {"Name": m, "ID": m, "MSPDir": str(msp_dir),
           "Policies": {"Readers": sig(f"OR('{m}.admin', '{m}.peer', '{m}.client')"),
                        "Writers": sig(f"OR('{m}.admin', '{m}.client')"),
                        "Admins": sig(f"OR('{m}.admin')"), "Endorsement": sig(f"OR('{m}.peer')")},
           "AnchorPeers": [{"Host": anchor[0], "Port": anchor[1]}]}
    ctx = work / f"configtx-{m}"
    ctx.mkdir(parents=True, exist_ok=True)
    (ctx / "configtx.yaml").write_text(yaml.safe_dump({"Organizations": [org]}, sort_keys=False))
    out = cli.tool("configtxgen", "-printOrg", m, "-configPath", str(ctx))
    group = json.loads(out[out.index("{"):out.rindex("}") + 1])
    if "AnchorPeers" not in group.get("values", {}):  # printOrg leaves them out: add the value as Fabric encodes it
        group.setdefault("values", {})["AnchorPeers"] = {
            "mod_policy": "Admins", "version": "0",
            "value": {"anchor_peers": [{"host": anchor[0], "port": anchor[1]}]}}
    return group


def add_org_envelope(cli: AdminCLI, msp_id: str, group: dict[str, Any], work: Path) -> Path:
    """The update envelope adding ``msp_id``'s ``group`` to the Application group (no signature yet)."""
    config = fetch_config(cli, work)
    return update_envelope(cli, config, with_application_org(config, msp_id, group), work)


def with_application_org(config: dict[str, Any], msp_id: str, group: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``config`` whose Application group also holds ``msp_id``'s ``group``."""
    out = copy.deepcopy(config)
    orgs = out["channel_group"]["groups"]["Application"]["groups"]
    if msp_id in orgs:
        raise FabricInputError(f"{msp_id} is already an organisation of {CHANNEL}")
    orgs[msp_id] = group
    return out


def application_orgs(config: dict[str, Any]) -> list[str]:
    """MSP ids of the channel's application organisations."""
    return sorted(config["channel_group"]["groups"]["Application"]["groups"])


def propose_org(directory: Path | None, i: int, *, work: Path | None = None) -> Path:
    """Org ``i``'s admin side: its CA and identities, then the update envelope adding it (no signature yet)."""
    cli = one_machine_cli(directory, 1)
    lay = cli.admin.lay
    work = work or lay.d / "config" / f"add-org{i}"
    work.mkdir(parents=True, exist_ok=True)
    _start_ca_and_enroll(cli.admin, lay.d, i)
    group = org_definition(cli, f"Org{i}MSP", lay.org_dir(i) / "msp", ("127.0.0.1", cli.admin.ports.peer(i)), work)
    return add_org_envelope(cli, f"Org{i}MSP", group, work)


def _start_ca_and_enroll(admin: Admin, d: Path, i: int) -> None:
    lay = admin.lay
    org = CaOrg(i, f"ca-org{i}", lay.org_domain(i), lay.org_dir(i), "peer", lay.peer_host(i),
                (("Admin", "admin"), ("User1", "client")))
    secret = secrets.token_hex(16)
    specs = read_specs(d)
    specs[org.ca_name] = ca_server_spec(admin.inst, d / "ca" / org.ca_name, org.ca_name, f"ca.{org.domain}",
                                        "127.0.0.1", admin.ports.ca(i), admin.ports.ca_operations(i), secret,
                                        lay.logs / f"{org.ca_name}.log")
    write_specs(d, specs)
    launch(d, org.ca_name, specs[org.ca_name])
    enroll_org(admin, lay, admin.ports, org, secret)


def join_org(directory: Path | None, i: int, say: Callable[[str], None] = lambda _m: None) -> NetworkInfo:
    """After the update is committed: org ``i``'s peer starts, joins, installs and approves the chaincodes."""
    admin = admin_for(directory)
    d, lay, inst, ports = admin.lay.d, admin.lay, admin.inst, admin.ports
    home = lay.peer_home(i)
    home.mkdir(parents=True, exist_ok=True)
    (home / "core.yaml").write_text(yaml.safe_dump(core_yaml(inst, lay, ports, i), sort_keys=False))
    name = f"peer{i}"
    specs = read_specs(d)
    specs[name] = ProcessSpec(argv=(str(inst.binary("peer")), "node", "start"), cwd=home,
                              env={"FABRIC_CFG_PATH": str(home), "FABRIC_LOGGING_SPEC": FABRIC_LOGGING_SPEC},
                              log=lay.logs / f"{name}.log", ports=(ports.peer(i), ports.peer_operations(i)),
                              marker=str(inst.binary("peer")))
    write_specs(d, specs)
    say(f"starting {name}")
    launch(d, name, specs[name])
    genesis = d / "config" / f"add-org{i}" / "genesis.block"
    admin.peer(i, "channel", "fetch", "0", str(genesis), "-c", CHANNEL, *admin.orderer_args,
               retries=10, retry_on=("SERVICE_UNAVAILABLE", "FORBIDDEN", "connection refused"))
    admin.peer(i, "channel", "join", "-b", str(genesis), retries=10, retry_on=("connection refused", "Unavailable"))
    wait_caught_up(one_machine_cli(d, i), one_machine_cli(d, 1))  # it approves once it knows it is a member
    info = load_network(d)
    for cc in info.chaincodes.values():
        say(f"{name}: install and approve {cc.label}")
        admin.peer(i, "lifecycle", "chaincode", "install", str(lay.chaincode / f"{cc.name}.tar.gz"))
        admin.peer(i, "lifecycle", "chaincode", "approveformyorg", *admin.orderer_args, "--channelID", CHANNEL,
                   "--name", cc.name, "--version", CHAINCODE_VERSION,
                   "--sequence", str(CHAINCODE_SEQUENCE), "--package-id", cc.package_id,
                   "--waitForEventTimeout", "120s", retries=10,
                   retry_on=("SERVICE_UNAVAILABLE", "connection refused", "Unavailable"), timeout=180.0)
    _add_to_network_json(d, admin, i)
    return load_network(d)


def height(cli: AdminCLI) -> int:
    """Block height of the channel on ``cli``'s peer (``peer channel getinfo``)."""
    out = cli.peer("channel", "getinfo", "-c", CHANNEL, timeout=30.0)
    return int(json.loads(out[out.index("{"):out.rindex("}") + 1])["height"])


def wait_caught_up(new: AdminCLI, reference: AdminCLI, timeout_s: float = 120.0) -> None:
    """Wait until ``new``'s peer has every block ``reference``'s peer had when this was called."""
    target = height(reference)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            if height(new) >= target:
                return
        except FabricNetworkError as exc:  # until it has the block that added its organisation,
            if "access denied" not in str(exc):  # the peer does not know its own admin
                raise
        if time.monotonic() > deadline:
            raise FabricNetworkError(f"the new peer did not reach height {target} within {timeout_s:.0f} s")
        time.sleep(0.2)


def _add_to_network_json(d: Path, admin: Admin, i: int) -> None:
    lay, ports = admin.lay, admin.ports
    raw = json.loads((d / "network.json").read_text())
    m = f"Org{i}MSP"
    raw["orgs"][f"Org{i}"] = {
        "msp_id": m,
        "ca": {"name": f"ca-org{i}", "endpoint": f"127.0.0.1:{ports.ca(i)}",
               "tls_ca_cert": str(d / "ca" / f"ca-org{i}" / "ca-cert.pem")},
        "peer": {"name": f"peer{i}", "endpoint": f"127.0.0.1:{ports.peer(i)}",
                 "tls_ca_cert": str(lay.peer_dir(i) / "tls" / "ca.crt"), "host_override": lay.peer_host(i),
                 "operations": f"127.0.0.1:{ports.peer_operations(i)}"},
        "admin": identity_dict(m, lay.user_dir(i, "Admin")),
        "client": identity_dict(m, lay.user_dir(i, "User1")),
    }
    write_json(d / "network.json", raw)


def add_member_org(channel_dir: Path, org_dir: Path, signers: list[Path], submitter: Path,
                   work: Path) -> None:
    """A consortium's new organisation (its member folder made by its admin, ``member.init_org``)
    joins: its public bundle gives its definition; the admins in the ``signers`` folders sign the
    update, the one in ``submitter`` signs and submits it; then the new admin joins its peer (once
    it has caught up) and approves the chaincodes."""
    from .member import approve, bundle_msp, export_bundle, join

    bundle = export_bundle(org_dir)
    creator = member_cli(signers[0] if signers else submitter, channel_dir)
    work.mkdir(parents=True, exist_ok=True)
    host, port = bundle["peer"]["anchor"]
    group = org_definition(creator, bundle["msp_id"], bundle_msp(bundle, work / "msp"), (host, int(port)), work)
    envelope = add_org_envelope(creator, bundle["msp_id"], group, work)
    for d in signers:
        sign_update(member_cli(d, channel_dir), envelope)
    submit_update(member_cli(submitter, channel_dir), envelope)
    join(org_dir, channel_dir)
    wait_caught_up(member_cli(org_dir, channel_dir), member_cli(submitter, channel_dir))
    approve(org_dir, channel_dir)


def add_organisation(directory: Path | None, i: int, signers: list[int], submitter: int,
                     say: Callable[[str], None] = lambda _m: None) -> NetworkInfo:
    """Org ``i`` joins the running channel: proposed by its admin, signed by the admins of
    ``signers`` and ``submitter`` (together a majority of the existing organisations), submitted
    by ``submitter``, then its peer joins (:func:`join_org`)."""
    d = state_dir(directory)
    say(f"Org{i}: CA, identities and its definition; the update envelope")
    envelope = propose_org(d, i)
    for org in signers:
        say(f"Org{org}'s admin signs")
        sign_update(one_machine_cli(d, org), envelope)
    say(f"Org{submitter}'s admin signs and submits")
    submit_update(one_machine_cli(d, submitter), envelope)
    return join_org(d, i, say)


# -- the same exchange between admins on separate hosts, one command each -------------------

#: an update envelope adding one organisation is a few kB; a larger file is refused unread
MAX_UPDATE_BYTES = 1 << 20


@dataclass(frozen=True)
class UpdateSummary:
    """What a configuration update envelope does, read back from the file itself."""

    channel: str
    adds: tuple[str, ...]  #: MSP ids of the application organisations it adds
    signers: tuple[str, ...]  #: MSP ids of the admins who signed it so far

    def line(self) -> str:
        signed = ", ".join(self.signers) or "nobody yet"
        return f"adds {', '.join(self.adds)} to {self.channel}; signed by {signed}"


def _org_admin(member_dir: Path, what: str) -> Any:
    from .member import open_member

    m = open_member(member_dir)
    if m.kind != "org":
        raise FabricInputError(f"{m.name} is an orderer node: an organisation's admin {what}")
    return m


def propose_member_org(member_dir: Path, channel_dir: Path, bundle_file: Path, out: Path, *,
                       fabric_home: Path | None = None) -> UpdateSummary:
    """An existing organisation's admin, in its own folder: the (unsigned) update envelope ``out``
    adding the organisation whose public bundle is ``bundle_file``. Its definition comes from
    ``configtxgen -printOrg`` over the bundle's certificates, the change from ``configtxlator
    compute_update`` against the channel's current configuration. Every input is checked before
    ``out`` is written; ``out`` is never overwritten."""
    from .member import bundle_msp, check_org_bundle, open_channel, read_bundle

    out = Path(out)
    if out.exists() or out.is_symlink():
        raise FabricInputError(f"{out} exists: an update is written to a new file")
    bundle = read_bundle(Path(bundle_file))
    msp_id, host, port = check_org_bundle(bundle, str(bundle_file))
    _org_admin(member_dir, "builds the update")
    ch = open_channel(channel_dir)
    taken = {b["msp_id"] for b in ch.bundles.values()}
    if msp_id in taken or bundle["name"].lower() in {n.lower() for n in ch.bundles}:  # names: as in a description
        raise FabricInputError(f"{bundle_file}: {bundle['name']} ({msp_id}) is already a member of {ch.name}")
    cli = member_cli(member_dir, channel_dir, fabric_home)
    with tempfile.TemporaryDirectory(prefix="uwbledger-update-") as tmp:
        work = Path(tmp)
        group = org_definition(cli, msp_id, bundle_msp(bundle, work / "msp"), (host, port), work)
        config = fetch_config(cli, work)
        if msp_id in application_orgs(config):  # joined after the channel folder was made
            raise FabricInputError(f"{bundle_file}: {msp_id} is already an organisation of {ch.name}")
        envelope = update_envelope(cli, config, with_application_org(config, msp_id, group), work)
        summary = read_update(cli, envelope, ch.name, work)
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(envelope, out)
    return summary


def read_update(cli: AdminCLI, path: Path, channel: str, work: Path) -> UpdateSummary:
    """The update envelope in ``path``, decoded (``configtxlator``) and checked: a configuration
    update of ``channel`` that adds application organisations and changes nothing else."""
    path = input_file(path, "update", MAX_UPDATE_BYTES, "an update envelope")
    try:
        cli.tool("configtxlator", "proto_decode", "--input", str(path), "--type", "common.Envelope",
                 "--output", str(work / "read_envelope.json"))
        env = json.loads((work / "read_envelope.json").read_text())
    except (FabricNetworkError, ValueError):
        raise FabricInputError(f"{path}: not a channel configuration update envelope") from None
    return summarize_update(env, channel, str(path))


def summarize_update(env: Any, channel: str, where: str) -> UpdateSummary:
    """What the decoded envelope ``env`` (``configtxlator proto_decode`` JSON) does: refused with one
    line naming ``where`` unless it is a configuration update of ``channel`` that adds application
    organisations and changes nothing else."""
    try:
        header = env["payload"]["header"]["channel_header"]
        data = env["payload"]["data"]
        update = data["config_update"]
        if (header.get("type"), header.get("channel_id"), update.get("channel_id")) != (CONFIG_UPDATE, channel, channel):
            raise FabricInputError(f"{where}: not a configuration update of channel {channel}")
        adds = _added_orgs(update, where)
        signers = tuple(s["signature_header"]["creator"]["mspid"] for s in data.get("signatures") or [])
        if not all(isinstance(m, str) and _MSP_RE.fullmatch(m) for m in signers):
            raise FabricInputError(f"{where}: a signature's creator has no MSP id")
    except FabricInputError:
        raise
    except (AttributeError, KeyError, TypeError, ValueError):  # a shape configtxlator does not write
        raise FabricInputError(f"{where}: not a channel configuration update envelope") from None
    return UpdateSummary(channel, adds, signers)


def _added_orgs(update: dict[str, Any], path: str) -> tuple[str, ...]:
    """MSP ids the update adds to the Application group; refused if it touches anything else
    (every other element of its write set is at its read set's version). Raises TypeError for a
    part that is not the table it should be."""
    def table(x: Any, key: str) -> dict[str, Any]:
        value = x.get(key) or {}
        if not isinstance(value, dict):
            raise TypeError(key)
        return value

    def version(x: Any) -> int:
        return int(x.get("version", 0))

    top_r, top_w = table(update, "read_set"), table(update, "write_set")
    read, write = table(table(top_r, "groups"), "Application"), table(table(top_w, "groups"), "Application")
    if set(table(top_w, "groups")) != {"Application"} or table(top_w, "values") or table(top_w, "policies") \
            or version(top_w) != version(top_r):
        raise FabricInputError(f"{path}: the update changes more than the channel's organisations")
    old, new = table(read, "groups"), table(write, "groups")
    adds = tuple(sorted(set(new) - set(old)))
    if not adds or set(old) - set(new):
        raise FabricInputError(f"{path}: the update adds no organisation (or removes one)")
    if not all(_MSP_RE.fullmatch(a) for a in adds):
        raise FabricInputError(f"{path}: the update adds an organisation whose name is not an MSP id")
    changed = [k for k in old if version(new[k]) != version(old[k])]
    for kind in ("values", "policies"):
        w, r = table(write, kind), table(read, kind)
        changed += [k for k in w if k not in r or version(w[k]) != version(r[k])]
    if changed:
        shown = ", ".join(sorted(k if _MSP_RE.fullmatch(k) else repr(k) for k in changed))
        raise FabricInputError(f"{path}: the update also changes {shown}")
    return adds


def sign_member_update(member_dir: Path, update: Path, *, fabric_home: Path | None = None) -> UpdateSummary:
    """An organisation's admin, in its own folder: check what the update in ``update`` does, then
    add its signature (made with its own key, in place). Returns the summary after signing."""
    from .install import installed
    from .member import peer_env

    m = _org_admin(member_dir, "signs the update")
    cli = AdminCLI(m.admin(installed(fabric_home)), peer_env(m), ())
    with tempfile.TemporaryDirectory(prefix="uwbledger-update-") as tmp:
        read_update(cli, update, m.consortium.channel, Path(tmp))
        sign_update(cli, Path(update).resolve())
        return read_update(cli, update, m.consortium.channel, Path(tmp))


def submit_member_update(member_dir: Path, channel_dir: Path, update: Path, *,
                         fabric_home: Path | None = None) -> UpdateSummary:
    """An organisation's admin, in its own folder: check the update, sign it and submit it to the
    ordering service; raises if the channel refuses it (e.g. too few admins signed)."""
    from .member import open_channel

    _org_admin(member_dir, "submits the update")
    cli = member_cli(member_dir, channel_dir, fabric_home)
    with tempfile.TemporaryDirectory(prefix="uwbledger-update-") as tmp:
        summary = read_update(cli, update, open_channel(channel_dir).name, Path(tmp))
        submit_update(cli, Path(update).resolve())
    return UpdateSummary(summary.channel, summary.adds, (*summary.signers, cli.env["CORE_PEER_LOCALMSPID"]))

