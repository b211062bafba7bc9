"""DWM1001 driver: line/TLV parsers and the CLI against a pty-based fake module."""

from __future__ import annotations

import json
import os
import select
import threading
import tty

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwbledger import cli
from uwbledger.io.dwm1001 import (
    AnchorRange,
    Dwm1001Error,
    Dwm1001Shell,
    LocationReport,
    encode_loc_get_response,
    parse_lec_line,
    parse_loc_get_response,
)

LINE = "DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,3.22,AN3,1150,0.00,0.00,2.25,4.01,POS,2.55,2.01,1.71,98"


def test_parse_full_line() -> None:
    rep = parse_lec_line(LINE + "\r\n")
    assert rep is not None
    assert [r.anchor_id for r in rep.ranges] == [0x1151, 0x0CA8, 0x111C, 0x1150]
    assert rep.ranges[0].position == (5.0, 8.0, 2.25)
    assert rep.ranges[2].distance_m == pytest.approx(3.22)
    assert rep.position == (2.55, 2.01, 1.71) and rep.quality == 98


def test_parse_without_position() -> None:
    rep = parse_lec_line("DIST,1,AN0,1151,5.00,8.00,2.25,6.44")
    assert rep is not None and rep.position is None and len(rep.ranges) == 1


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "dwm> ",
        "lec",
        "DWM1001 TWR Real Time Location System",
        "DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8",  # truncated
        "DIST,2,AN0,1151,5.00,8.00,2.25,6.44",  # count mismatch
        "DIST,1,AN0,11Z1,5.00,8.00,2.25,6.44",  # bad hex
        "DIST,1,AN0,1151,5.00,8.00,2.25,-1.0",  # negative distance
        "DIST,1,AN0,1151,5.00,nan,2.25,1.0",  # NaN
        "DIST,1,AN0,1151,5.00,8.00,2.25,6.44,POS,1,2",  # short POS
        "DIST,1,AN0,1151,5.00,8.00,2.25,6.44,POS,1,2,3,150",  # quality out of range
        "DIST,x,AN0",
        "\x00\xff\xfeDIST,,,",
    ],
)
def test_parse_rejects_garbage(bad: str) -> None:
    assert parse_lec_line(bad) is None


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=120))
def test_parse_never_raises(text: str) -> None:
    rep = parse_lec_line(text)
    if rep is not None:
        assert all(r.distance_m >= 0 for r in rep.ranges)


coord = st.floats(-100, 100, allow_nan=False).map(lambda v: round(v, 3))


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 0xFFFF), coord, coord, coord, st.floats(0, 100).map(lambda v: round(v, 3)),
                       st.integers(0, 100)), max_size=6),
    st.tuples(coord, coord, coord),
    st.integers(0, 100),
)
def test_tlv_round_trip(anchors, pos, q) -> None:
    rep = LocationReport(
        tuple(AnchorRange(i, a, (x, y, z), d, dq) for i, (a, x, y, z, d, dq) in enumerate(anchors)), pos, q
    )
    back = parse_loc_get_response(encode_loc_get_response(rep))
    assert back.position == pytest.approx(pos, abs=1e-3) and back.quality == q
    assert [r.anchor_id for r in back.ranges] == [a[0] for a in anchors]
    assert [r.distance_m for r in back.ranges] == pytest.approx([a[4] for a in anchors], abs=1e-3)


def test_tlv_known_bytes() -> None:
    # position (1.000, -2.500, 0.250) m, quality 77; one anchor 0x1151 at 3.210 m
    data = bytes.fromhex("400100" "410d" "e8030000" "3cf6ffff" "fa000000" "4d"
                         "4915" "01" "5111" "8a0c0000" "64" "00000000" "00000000" "00000000" "64")
    rep = parse_loc_get_response(data)
    assert rep.position == (1.0, -2.5, 0.25) and rep.quality == 77
    assert rep.ranges[0].anchor_id == 0x1151 and rep.ranges[0].distance_m == 3.21


def test_tlv_errors_named() -> None:
    with pytest.raises(Dwm1001Error, match="error 3"):
        parse_loc_get_response(bytes([0x40, 1, 3]))
    with pytest.raises(Dwm1001Error, match="announces"):
        parse_loc_get_response(bytes([0x40, 1, 0, 0x41, 13, 0, 0]))


class FakeDwm1001:
    """A pty whose far end behaves like a DWM1001 in shell mode (and answers TLV dwm_loc_get)."""

    def __init__(self, lines: list[str], tlv_answer: bytes | None = None, answer_shell: bool = True,
                 streaming: bool = False) -> None:
        """``streaming``: the module was left streaming ``lec`` (by an earlier program): it sends
        its lines every 50 ms and answers carriage returns with no prompt."""
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.lines = lines
        self.tlv_answer = tlv_answer
        self.answer_shell = answer_shell
        self.received = bytearray()
        self.streaming = streaming
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        buf = bytearray()
        left_streaming = self.streaming
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                if left_streaming and self.streaming:
                    for ln in self.lines:
                        os.write(self.master, ln.encode("latin-1") + b"\r\n")
                continue
            try:
                data = os.read(self.master, 256)
            except OSError:
                return
            buf += data
            self.received += data
            if self.tlv_answer is not None and b"\x0c\x00" in buf:
                buf.clear()
                os.write(self.master, self.tlv_answer)
            if self.answer_shell and buf.endswith(b"\r\r") and not (left_streaming and self.streaming):
                buf.clear()
                os.write(self.master, b"\r\nDWM1001 TWR Real Time Location System\r\n\r\nCopyright :  2016-2019 LEAPS and Decawave\r\n\r\ndwm> ")
            elif b"lec\r" in buf:
                buf.clear()
                self.streaming = not self.streaming  # the shell's stream commands toggle
                if self.streaming:
                    os.write(self.master, b"lec\r\n")
                    for ln in self.lines:
                        os.write(self.master, ln.encode("latin-1") + b"\r\n")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1)
        os.close(self.master)
        os.close(self.slave)


def _lines() -> list[str]:
    return [
        "dwm> ",
        LINE,
        "DIST,4,AN0,1151,5.00,8.00,2.25,6.",  # cut line
        "\xff\xfe\x00garbage",
        "DIST,2,AN0,1151,5.00,8.00,2.25,6.40,AN1,0CA8,0.00,8.00,2.25,6.52",
        "[000123.456 INF] some log line",
        "DIST,1,AN0,1151,5.00,8.00,2.25,6.38,POS,2.50,2.00,1.70,90",
    ]


def test_shell_reader_skips_garbled_lines() -> None:
    fake = FakeDwm1001(_lines())
    try:
        with Dwm1001Shell(fake.path, timeout_s=0.5) as dev:
            dev.enter_shell()
            dev.start_lec()
            reps = list(dev.reports(3))
        assert [len(r.ranges) for r in reps] == [4, 2, 1]
        assert reps[2].position == (2.5, 2.0, 1.7)
        assert dev.stats.rejected_count == 3
        import time

        deadline = time.monotonic() + 3
        while fake.received.count(b"lec\r") < 2 and time.monotonic() < deadline:
            time.sleep(0.01)  # the fake reads asynchronously
        assert b"\r\r" in fake.received and fake.received.count(b"lec\r") == 2  # on, then off when leaving
    finally:
        fake.close()


def test_a_module_already_streaming_lec_is_read() -> None:
    fake = FakeDwm1001([LINE], streaming=True)
    try:
        with Dwm1001Shell(fake.path, timeout_s=0.5) as dev:
            dev.enter_shell(attempts=1)
            dev.start_lec()
            reps = list(dev.reports(3))
            assert dev.already_streaming
        assert [len(r.ranges) for r in reps] == [4, 4, 4]
        assert b"lec" not in fake.received and fake.streaming  # not toggled off: left as it was found
    finally:
        fake.close()


def test_shell_no_prompt_is_a_clear_error() -> None:
    fake = FakeDwm1001([], answer_shell=False)
    try:
        with pytest.raises(Dwm1001Error, match="shell mode"):
            with Dwm1001Shell(fake.path, timeout_s=0.2) as dev:
                dev.enter_shell(attempts=1)
    finally:
        fake.close()


def test_cli_read_json(capsys: pytest.CaptureFixture[str]) -> None:
    fake = FakeDwm1001(_lines())
    try:
        rc = cli.main(["dwm1001", "read", fake.path, "--count", "3", "--json", "--timeout", "0.5"])
    finally:
        fake.close()
    out, err = capsys.readouterr()
    assert rc == 0
    objs = [json.loads(x) for x in out.splitlines()]
    assert len(objs) == 3
    assert objs[0]["ranges"][1]["anchor_id"] == "0CA8"
    assert objs[1]["ranges"][1]["distance_m"] == pytest.approx(6.52)
    assert "skipped 3" in err


def test_cli_read_tlv(capsys: pytest.CaptureFixture[str]) -> None:
    rep = LocationReport((AnchorRange(0, 0x1151, (5.0, 8.0, 2.25), 6.44, 90),), (2.55, 2.01, 1.71), 98)
    fake = FakeDwm1001([], tlv_answer=encode_loc_get_response(rep), answer_shell=False)
    try:
        rc = cli.main(["dwm1001", "read", fake.path, "--tlv", "--count", "2", "--rate", "50", "--timeout", "0.5"])
    finally:
        fake.close()
    out, _ = capsys.readouterr()
    assert rc == 0
    assert out.count("1151=6.44m") == 2 and "pos=(2.55,2.01,1.71) q=98" in out


def test_cli_bad_port(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["dwm1001", "read", "/nonexistent/ttyX", "--count", "1"])
    assert rc == 1
    assert "cannot open serial port" in capsys.readouterr().err


def test_cli_publishes_ranges_to_ros2(capsys: pytest.CaptureFixture[str]) -> None:
    """DWM1001 (fake pty) -> 'uwbledger dwm1001 read --ros2' -> DDS -> a Ros2Bridge subscriber on loopback."""
    import time

    from uwbledger.ros2.bridge import Ros2Bridge

    dom = 100 + (os.getpid() + 37) % 100
    fake = FakeDwm1001(_lines())
    try:
        with Ros2Bridge(dom) as sub:
            sub.subscribe_ranges([7, 1, 2], both_orders=True)
            rc = cli.main(["dwm1001", "read", fake.path, "--count", "3", "--timeout", "0.5", "--ros2", str(dom),
                           "--tag-id", "7", "--anchor-map", "1151:1,0CA8:2", "--ros2-wait", "10"])
            deadline = time.monotonic() + 5
            got = []
            while len(got) < 5 and time.monotonic() < deadline:
                got += sub.take_ranges()
                time.sleep(0.02)
    finally:
        fake.close()
    err = capsys.readouterr().err
    assert rc == 0
    # reports: 4 anchors (2 mapped), 2 anchors (both mapped), 1 anchor (mapped) -> 5 ranges published
    assert sorted((s.i, s.j, round(s.range_m, 2)) for s in got) == sorted(
        [(7, 1, 6.44), (7, 2, 6.5), (7, 1, 6.4), (7, 2, 6.52), (7, 1, 6.38)])
    assert "111C is not in --anchor-map" in err


def test_cli_ros2_argument_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["dwm1001", "read", "/dev/null", "--ros2", "5"]) == 2
    assert "--tag-id" in capsys.readouterr().err
    assert cli.main(["dwm1001", "read", "/dev/null", "--ros2", "5", "--tag-id", "3", "--anchor-map", "zz:1"]) == 2
    assert "not HEX:ID" in capsys.readouterr().err
