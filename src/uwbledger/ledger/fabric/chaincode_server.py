"""Chaincode-as-a-service server: the peer dials us on ``protos.Chaincode/Connect``.

Usage::

    python -m uwbledger.ledger.fabric.chaincode_server --chaincode pathtracking \\
        --address 127.0.0.1:9999 --package-id pathtracking_1.0:<hash> \\
        [--tls-cert server.crt --tls-key server.key [--client-ca peer-ca.pem]]

The same contract objects as the embedded ledger run here, through
:class:`uwbledger.ledger.fabric.shim.ChaincodeHandler`. Every peer that has
the chaincode installed opens its own stream; each stream carries many
concurrent transactions.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import grpc
from fabric_protos.peer import chaincode_shim_pb2_grpc

from uwbledger.ledger.api import SmartContract
from uwbledger.ledger.fabric.shim import ChaincodeHandler

log = logging.getLogger("uwbledger.chaincode_server")


def load_contract(name: str) -> SmartContract:
    """The contract object of chaincode ``name`` from :mod:`uwbledger.ledger.contracts`."""
    from uwbledger.ledger.contracts import all_contracts  # the Ledger room's contracts, run unchanged

    contracts = all_contracts()
    if name not in contracts:
        raise SystemExit(f"chaincode_server: no contract named {name!r} (known: {sorted(contracts)})")
    return contracts[name]


class ChaincodeService(chaincode_shim_pb2_grpc.ChaincodeServicer):
    """gRPC servicer: one :class:`ChaincodeHandler` per peer stream."""

    def __init__(self, contract: SmartContract, package_id: str, *, tx_workers: int = 64):
        self.contract = contract
        self.package_id = package_id
        self.executor = ThreadPoolExecutor(max_workers=tx_workers, thread_name_prefix="cc-tx")
        self.streams = 0
        self._lock = threading.Lock()

    def Connect(self, request_iterator, context):  # noqa: N802 - gRPC method name
        with self._lock:
            self.streams += 1
            n = self.streams
        peer = context.peer()
        log.info("peer stream %d from %s", n, peer)
        handler = ChaincodeHandler(self.contract, self.package_id, executor=self.executor)
        context.add_callback(handler.close)
        try:
            yield from handler.run(request_iterator)
        finally:
            handler.close()
            log.info("peer stream %d from %s ended", n, peer)


def _server_options() -> list[tuple[str, int]]:
    return [
        ("grpc.max_receive_message_length", 100 * 1024 * 1024),
        ("grpc.max_send_message_length", 100 * 1024 * 1024),
        # Accept the peer's keepalive pings on idle streams.
        ("grpc.http2.min_ping_interval_without_data_ms", 5000),
        ("grpc.keepalive_permit_without_calls", 1),
    ]


def _bind(server, address: str, tls_cert: bytes | None, tls_key: bytes | None, client_ca: bytes | None) -> int:
    if tls_cert is not None or tls_key is not None:
        if tls_cert is None or tls_key is None:
            raise ValueError("TLS needs both a certificate and a key")
        creds = grpc.ssl_server_credentials(
            [(tls_key, tls_cert)], root_certificates=client_ca, require_client_auth=client_ca is not None
        )
        port = server.add_secure_port(address, creds)
    else:
        if client_ca is not None:
            raise ValueError("--client-ca needs --tls-cert and --tls-key")
        port = server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"cannot bind chaincode server to {address}")
    return port


def build_server(
    contract: SmartContract,
    package_id: str,
    address: str,
    *,
    tls_cert: bytes | None = None,
    tls_key: bytes | None = None,
    client_ca: bytes | None = None,
    max_streams: int = 64,
) -> tuple[grpc.Server, int]:
    """Create (not start) the server; returns ``(server, bound_port)``.

    The synchronous gRPC server is used on purpose: an asyncio variant
    (event loop for the stream, contracts in threads) was measured at the
    same CPU per message (about 0.35 ms per state call, grpc-python's own
    cost) and higher latency, so it was not kept.

    Each peer stream holds one of the ``max_streams`` server threads for its
    whole life (a restarted peer opens a new one while the old one is torn
    down), so the pool is sized well above the six peers.

    With ``tls_cert``/``tls_key`` the server speaks TLS; with ``client_ca`` it
    also requires the peer's client certificate signed by that CA.
    """
    server = grpc.server(ThreadPoolExecutor(max_workers=max_streams, thread_name_prefix="cc-stream"),
                         options=_server_options())
    chaincode_shim_pb2_grpc.add_ChaincodeServicer_to_server(ChaincodeService(contract, package_id), server)
    return server, _bind(server, address, tls_cert, tls_key, client_ca)


def _read(path: str | None) -> bytes | None:
    if path is None:
        return None
    p = Path(path).expanduser()
    try:
        return p.read_bytes()
    except OSError as exc:
        raise SystemExit(f"chaincode_server: cannot read {p}: {exc.strerror}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m uwbledger.ledger.fabric.chaincode_server", description=__doc__.splitlines()[0])
    ap.add_argument("--chaincode", required=True, choices=["pathtracking", "roleallocation", "trust"])
    ap.add_argument("--address", required=True, help="HOST:PORT to listen on (loopback)")
    ap.add_argument("--package-id", required=True, help="the chaincode package id the peer knows (label:hash)")
    ap.add_argument("--tls-cert", help="server TLS certificate (PEM)")
    ap.add_argument("--tls-key", help="server TLS private key (PEM)")
    ap.add_argument("--client-ca", help="CA (PEM) that signs the peers' TLS client certificates; enables mutual TLS")
    ap.add_argument("--log-level", default="INFO")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    contract = load_contract(args.chaincode)
    if args.chaincode == "roleallocation":
        # Warm up: the contract imports the role engine (numpy) on its first
        # AllocateRoles; doing it now keeps that import out of an endorsement.
        try:
            importlib.import_module("uwbledger.roles")
        except ImportError as exc:  # the contract itself reports this on every call
            log.error("role allocation engine unavailable: %s", exc)
    server, port = build_server(
        contract,
        args.package_id,
        args.address,
        tls_cert=_read(args.tls_cert),
        tls_key=_read(args.tls_key),
        client_ca=_read(args.client_ca),
    )
    server.start()
    log.info("chaincode %s (package %s) listening on %s (port %d, tls=%s)", args.chaincode, args.package_id, args.address, port, bool(args.tls_cert))
    print(f"listening {args.address.rsplit(':', 1)[0]}:{port}", flush=True)

    stop = threading.Event()

    def _on_signal(signum, _frame):
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    stop.wait()
    server.stop(grace=2).wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
