"""Process supervision without a network: typed specs, processes.json, launch / find / stop by pid."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwbledger.ledger.fabric import processes
from uwbledger.ledger.fabric.layout import FabricNetworkError
from uwbledger.ledger.fabric.ports import Ports, free_port_base, port_open

_text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"), max_size=20)


@given(argv=st.lists(_text, min_size=1, max_size=5), env=st.dictionaries(_text, _text, max_size=3),
       ports=st.lists(st.integers(1, 65535), max_size=4), marker=_text)
def test_spec_round_trips_through_processes_json(argv: list[str], env: dict[str, str], ports: list[int],
                                                  marker: str) -> None:
    spec = processes.ProcessSpec(argv=tuple(argv), cwd=Path("/x"), log=Path("/x/l.log"), ports=tuple(ports),
                                 marker=marker, env=env)
    doc = json.loads(json.dumps(spec.to_json()))
    assert list(doc) == ["argv", "cwd", "env", "log", "ports", "marker"]  # the file's format
    assert processes.ProcessSpec.from_json(doc) == spec


def test_read_specs_of_a_directory_without_a_network_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FabricNetworkError, match="processes.json does not exist"):
        processes.read_specs(tmp_path)


def test_launch_waits_for_the_port_and_stop_finds_it_by_pid(tmp_path: Path) -> None:
    port = Ports(free_port_base([21500, 22500, 23500, 25500, 26500])).orderer  # a port that is free now
    server = ("import socket, time; s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); "
              f"time.sleep(0.3); s.bind(('127.0.0.1', {port})); s.listen(); time.sleep(60)  # uwb-test-listener")
    spec = processes.ProcessSpec(argv=(sys.executable, "-c", server), cwd=tmp_path, log=tmp_path / "logs" / "l.log",
                                 ports=(port,), marker="uwb-test-listener")
    processes.write_specs(tmp_path, {"listener": spec})
    assert processes.read_specs(tmp_path) == {"listener": spec}
    pid = processes.launch(tmp_path, "listener", spec, timeout=30)
    try:
        assert port_open(port)
        assert processes.running_pid(tmp_path, "listener", spec) == pid
        with pytest.raises(FabricNetworkError, match="already running"):
            processes.launch(tmp_path, "listener", spec)
        processes.stop_process(tmp_path, "listener")
        assert processes.running_pid(tmp_path, "listener", spec) is None
        with pytest.raises(FabricNetworkError, match="is not running"):
            processes.stop_process(tmp_path, "listener")
    finally:
        processes.terminate(pid, spec.marker, kill=True)


def test_a_process_that_exits_while_starting_is_an_error_with_its_log(tmp_path: Path) -> None:
    spec = processes.ProcessSpec(argv=(sys.executable, "-c", "print('bye'); raise SystemExit(3)"), cwd=tmp_path,
                                 log=tmp_path / "l.log", ports=(1,), marker="never")
    with pytest.raises(FabricNetworkError, match=r"(?s)exited with code 3 while starting.*bye"):
        processes.launch(tmp_path, "quitter", spec)


def test_a_spec_in_a_namespace_keeps_its_namespace_and_address() -> None:
    spec = processes.ProcessSpec(argv=("peer", "node", "start"), cwd=Path("/x"), log=Path("/x/p.log"), ports=(7051,),
                                 marker="peer", netns="uwb1-org1", address="10.211.0.1")
    doc = spec.to_json()
    assert doc["netns"] == "uwb1-org1" and doc["address"] == "10.211.0.1"
    assert processes.ProcessSpec.from_json(json.loads(json.dumps(doc))) == spec
    assert spec.command() == ["ip", "netns", "exec", "uwb1-org1", "peer", "node", "start"]
