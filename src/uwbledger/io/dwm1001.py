"""Decawave DWM1001 (PANS firmware) serial driver: shell mode ``lec`` stream and TLV ``dwm_loc_get``.

The module's UART (115200 8N1) speaks two protocols:

* **Shell mode** — entered by sending two carriage returns within a second; the
  module answers with a ``dwm>`` prompt. ``lec`` toggles a stream of CSV lines,
  one per location update::

      DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,...,POS,2.55,2.01,1.71,98

  i.e. ``DIST``, the anchor count, then per anchor ``AN<index>``, its 16-bit id
  in hex, its x, y, z and the measured distance (metres); ``POS`` x, y, z
  (metres) and a quality factor (0-100) only when the module has a position.
* **TLV mode** (generic API) — binary type-length-value frames. ``dwm_loc_get``
  is the request ``0C 00``; the answer is an error-code TLV ``40 01 <err>``, a
  position TLV ``41 0D`` (x, y, z as int32 little-endian millimetres, quality
  uint8) and a distances TLV (``49`` on a tag: per anchor a 16-bit address,
  int32 mm distance, uint8 quality and a 13-byte position; ``48`` on an anchor:
  per neighbour a 64-bit address, int32 mm distance, uint8 quality).

The serial transport is pyserial. The line and frame parsers are pure functions
written here by hand because no library parses the PANS formats; they never
raise on garbage: malformed lines are counted and skipped, so a stream with
garbled or unrelated lines (boot banners, echoes, partial lines) is tolerated.

Positions are in the module's own anchor frame (metres), as configured on the
network; distances are metres.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator, Protocol

from uwbledger.errors import UwbledgerError


class Dwm1001Error(UwbledgerError, RuntimeError):
    """The module did not answer as the PANS API specifies (message says how)."""


@dataclass(frozen=True)
class AnchorRange:
    """One anchor entry of a DWM1001 location report."""

    index: int  #: position in the report (``AN<index>``)
    anchor_id: int  #: 16-bit UWB short address
    position: tuple[float, float, float] | None  #: anchor position, metres (module frame)
    distance_m: float  #: measured distance, metres
    quality: int | None = None  #: distance quality (TLV only), 0-100


@dataclass(frozen=True)
class LocationReport:
    """A parsed ``lec`` line or ``dwm_loc_get`` answer."""

    ranges: tuple[AnchorRange, ...]
    position: tuple[float, float, float] | None = None  #: tag position, metres (module frame)
    quality: int | None = None  #: position quality factor, 0-100
    t_s: float | None = None  #: host receive time, seconds (time.monotonic), if known

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["ranges"] = [
            {**asdict(r), "anchor_id": f"{r.anchor_id:04X}"} for r in self.ranges
        ]
        return d


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def parse_lec_line(line: str) -> LocationReport | None:
    """Parse one ``lec`` CSV line; return ``None`` for anything that is not a valid report.

    Accepts the line with or without trailing CR/LF and a ``dwm>`` prompt
    prefix. A line is rejected as a whole (``None``) when its anchor count does
    not match its entries, a number does not parse or is not finite, a
    distance is negative, or an id is not 16-bit hex: a partial, garbled report
    must not publish wrong ranges.
    """
    s = line.strip()
    if s.startswith("dwm>"):
        s = s[4:].strip()
    start = s.find("DIST,")
    if start < 0:
        return None
    fields = [f.strip() for f in s[start:].split(",")]
    try:
        count = int(fields[1])
    except (IndexError, ValueError):
        return None
    if count < 0 or count > 64:
        return None
    pos = 2
    ranges: list[AnchorRange] = []
    try:
        for _ in range(count):
            tag, hex_id, xs, ys, zs, ds = fields[pos:pos + 6]
            if len(fields[pos:pos + 6]) != 6 or not tag.startswith("AN"):
                return None
            idx = int(tag[2:])
            if not (1 <= len(hex_id) <= 4):
                return None
            aid = int(hex_id, 16)
            x, y, z, d = float(xs), float(ys), float(zs), float(ds)
            if not _finite(x, y, z, d) or d < 0:
                return None
            ranges.append(AnchorRange(idx, aid, (x, y, z), d))
            pos += 6
    except ValueError:
        return None
    rest = fields[pos:]
    position = None
    quality = None
    if rest and rest != [""]:
        if rest[0] != "POS" or len(rest) != 5:
            return None
        try:
            x, y, z = float(rest[1]), float(rest[2]), float(rest[3])
            q = int(rest[4])
        except ValueError:
            return None
        if not _finite(x, y, z) or not (0 <= q <= 100):
            return None
        position, quality = (x, y, z), q
    return LocationReport(tuple(ranges), position, quality)


# --- TLV -----------------------------------------------------------------

TLV_LOC_GET = bytes([0x0C, 0x00])  #: dwm_loc_get request
TLV_ERR = 0x40
TLV_POS = 0x41
TLV_RNG_AN_DIST = 0x48  #: anchor mode: neighbours, 8-byte address
TLV_RNG_AN_POS_DIST = 0x49  #: tag mode: anchors with positions, 2-byte address


def _split_tlv(data: bytes) -> list[tuple[int, bytes]]:
    out = []
    i = 0
    while i < len(data):
        if i + 2 > len(data):
            raise Dwm1001Error(f"truncated TLV header at byte {i} of {len(data)}")
        t, n = data[i], data[i + 1]
        if i + 2 + n > len(data):
            raise Dwm1001Error(f"TLV type 0x{t:02X} announces {n} bytes, only {len(data) - i - 2} left")
        out.append((t, data[i + 2:i + 2 + n]))
        i += 2 + n
    return out


def _mm_pos(b: bytes) -> tuple[tuple[float, float, float], int]:
    x, y, z, q = struct.unpack("<iiiB", b)
    return (x / 1000.0, y / 1000.0, z / 1000.0), q


def parse_loc_get_response(data: bytes) -> LocationReport:
    """Decode the answer to ``dwm_loc_get`` (``0C 00``) into a :class:`LocationReport`.

    Raises :class:`Dwm1001Error` naming the problem for a non-zero error code
    or a malformed frame.
    """
    tlvs = _split_tlv(data)
    if not tlvs or tlvs[0][0] != TLV_ERR or len(tlvs[0][1]) != 1:
        raise Dwm1001Error(f"dwm_loc_get: answer does not start with an error-code TLV: {data.hex(' ')}")
    err = tlvs[0][1][0]
    if err != 0:
        names = {1: "unknown command or broken TLV frame", 2: "internal error", 3: "invalid parameter", 4: "busy", 5: "operation not permitted"}
        raise Dwm1001Error(f"dwm_loc_get: module returned error {err} ({names.get(err, 'unknown')})")
    position = None
    quality = None
    ranges: list[AnchorRange] = []
    for t, v in tlvs[1:]:
        if t == TLV_POS:
            if len(v) != 13:
                raise Dwm1001Error(f"position TLV has {len(v)} bytes, expected 13")
            position, quality = _mm_pos(v)
        elif t == TLV_RNG_AN_POS_DIST:
            if not v:
                continue
            cnt = v[0]
            if len(v) != 1 + 20 * cnt:
                raise Dwm1001Error(f"distances TLV 0x49: {cnt} anchors need {1 + 20 * cnt} bytes, got {len(v)}")
            for k in range(cnt):
                e = v[1 + 20 * k:1 + 20 * (k + 1)]
                addr, dist_mm, dq = struct.unpack("<HiB", e[:7])
                apos, _ = _mm_pos(e[7:])
                ranges.append(AnchorRange(k, addr, apos, dist_mm / 1000.0, dq))
        elif t == TLV_RNG_AN_DIST:
            if not v:
                continue
            cnt = v[0]
            if len(v) != 1 + 13 * cnt:
                raise Dwm1001Error(f"distances TLV 0x48: {cnt} entries need {1 + 13 * cnt} bytes, got {len(v)}")
            for k in range(cnt):
                e = v[1 + 13 * k:1 + 13 * (k + 1)]
                addr, dist_mm, dq = struct.unpack("<QiB", e)
                ranges.append(AnchorRange(k, addr & 0xFFFF, None, dist_mm / 1000.0, dq))
        # other TLVs (e.g. future firmware additions) are ignored
    return LocationReport(tuple(ranges), position, quality)


def encode_loc_get_response(report: LocationReport, *, tag: bool = True) -> bytes:
    """Encode a report as the module would answer ``dwm_loc_get`` (used by test fakes)."""
    out = bytearray([TLV_ERR, 1, 0])
    pos = report.position or (0.0, 0.0, 0.0)
    out += bytes([TLV_POS, 13]) + struct.pack("<iiiB", *(round(c * 1000) for c in pos), report.quality or 0)
    if tag:
        body = bytearray([len(report.ranges)])
        for r in report.ranges:
            ap = r.position or (0.0, 0.0, 0.0)
            body += struct.pack("<HiB", r.anchor_id, round(r.distance_m * 1000), r.quality or 0)
            body += struct.pack("<iiiB", *(round(c * 1000) for c in ap), 100)
        out += bytes([TLV_RNG_AN_POS_DIST, len(body)]) + body
    else:
        body = bytearray([len(report.ranges)])
        for r in report.ranges:
            body += struct.pack("<QiB", r.anchor_id, round(r.distance_m * 1000), r.quality or 0)
        out += bytes([TLV_RNG_AN_DIST, len(body)]) + body
    return bytes(out)


# --- transport -----------------------------------------------------------


class _Port(Protocol):
    def write(self, data: bytes) -> int | None: ...
    def read(self, size: int = 1) -> bytes: ...
    def readline(self) -> bytes: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


@dataclass
class StreamStats:
    lines: int = 0  #: lines read
    reports: int = 0  #: valid reports
    rejected: list[str] = field(default_factory=list)  #: first rejected lines (at most 20)
    rejected_count: int = 0


def open_port(port: str, baudrate: int = 115200, timeout_s: float = 1.0) -> _Port:
    """Open a serial port (or any pyserial URL, e.g. ``loop://``) at 8N1."""
    import serial  # pyserial

    try:
        return serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s)
    except serial.SerialException as exc:
        raise Dwm1001Error(f"cannot open serial port {port!r}: {exc}") from exc


class Dwm1001Shell:
    """Shell-mode client: enter the shell, start ``lec``, iterate parsed reports.

    ``port`` is a device path / pyserial URL or an already open pyserial-like
    object. Use as a context manager; leaving stops ``lec`` (the shell's stream
    commands toggle: sending ``lec`` again turns the stream off).
    """

    PROMPT = b"dwm>"

    def __init__(self, port: str | _Port, *, baudrate: int = 115200, timeout_s: float = 1.0) -> None:
        self._own = isinstance(port, str)
        self.port: _Port = open_port(port, baudrate, timeout_s) if isinstance(port, str) else port
        self.timeout_s = timeout_s
        self.stats = StreamStats()
        self._streaming = False
        #: the module was streaming ``lec`` when we connected (left so when we leave)
        self.already_streaming = False
        self._pending: list[LocationReport] = []

    def __enter__(self) -> "Dwm1001Shell":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        try:
            if self._streaming and not self.already_streaming:  # stop what we started, only
                self.port.write(b"lec\r")
                self._streaming = False
        finally:
            if self._own:
                self.port.close()

    def enter_shell(self, attempts: int = 3) -> None:
        """Send two carriage returns and wait for the ``dwm>`` prompt.

        A module left streaming ``lec`` by an earlier program may answer with report lines
        and no prompt: a valid report line counts as "in the shell, already streaming"
        (then :meth:`start_lec` does not send ``lec``, which would toggle the stream off),
        and the reports read meanwhile are the first ones :meth:`reports` yields.
        """
        last: Exception | None = None
        for _ in range(attempts):
            self.port.reset_input_buffer()
            self.port.write(b"\r")
            time.sleep(0.05)
            self.port.write(b"\r")
            try:
                self._await_prompt_or_stream(time.monotonic() + self.timeout_s)
                return
            except Dwm1001Error as exc:
                last = exc
        raise Dwm1001Error(f"could not enter shell mode after {attempts} attempts: {last}")

    def _await_prompt_or_stream(self, deadline: float) -> None:
        buf = bytearray()
        while time.monotonic() < deadline:
            chunk = self.port.read(1)
            if not chunk:
                continue
            buf += chunk
            if buf.endswith(self.PROMPT):
                return
            if chunk == b"\n":
                line = bytes(buf).rsplit(b"\n", 2)[-2].decode("ascii", errors="replace")
                rep = parse_lec_line(line)
                if rep is not None:
                    self.already_streaming = self._streaming = True
                    self._pending.append(LocationReport(rep.ranges, rep.position, rep.quality, t_s=time.monotonic()))
                    return
        raise Dwm1001Error(
            f"no {self.PROMPT.decode()!r} and no lec report from the module within {self.timeout_s:.1f} s "
            f"(got {bytes(buf[-80:])!r}); is it a DWM1001 with PANS firmware at 115200 baud?"
        )

    def start_lec(self) -> None:
        """Start the ``lec`` stream (nothing to send if the module is streaming already)."""
        if self.already_streaming:
            return
        self.port.write(b"lec\r")
        self._streaming = True

    def reports(self, count: int | None = None, *, max_idle_s: float | None = None) -> Iterator[LocationReport]:
        """Yield parsed reports, skipping garbled/unrelated lines (counted in :attr:`stats`).

        Stops after ``count`` reports, or raises :class:`Dwm1001Error` when no
        line at all arrives for ``max_idle_s`` seconds (default 5 x timeout).
        """
        idle_limit = max_idle_s if max_idle_s is not None else 5 * self.timeout_s
        last = time.monotonic()
        got = 0
        while self._pending and (count is None or got < count):
            self.stats.lines += 1
            self.stats.reports += 1
            got += 1
            yield self._pending.pop(0)
        while count is None or got < count:
            raw = self.port.readline()
            if not raw:
                if time.monotonic() - last > idle_limit:
                    raise Dwm1001Error(f"no data from the module for {idle_limit:.1f} s after {got} reports")
                continue
            last = time.monotonic()
            self.stats.lines += 1
            text = raw.decode("ascii", errors="replace")
            rep = parse_lec_line(text)
            if rep is None:
                stripped = text.strip()
                if stripped and stripped not in ("dwm>", "lec"):
                    self.stats.rejected_count += 1
                    if len(self.stats.rejected) < 20:
                        self.stats.rejected.append(stripped)
                continue
            self.stats.reports += 1
            got += 1
            yield LocationReport(rep.ranges, rep.position, rep.quality, t_s=last)


class Dwm1001Tlv:
    """TLV (generic API) client. Only ``dwm_loc_get`` is implemented."""

    def __init__(self, port: str | _Port, *, baudrate: int = 115200, timeout_s: float = 1.0) -> None:
        self._own = isinstance(port, str)
        self.port: _Port = open_port(port, baudrate, timeout_s) if isinstance(port, str) else port
        self.timeout_s = timeout_s

    def __enter__(self) -> "Dwm1001Tlv":
        return self

    def __exit__(self, *exc: object) -> None:
        if self._own:
            self.port.close()

    def _read_exact(self, n: int, deadline: float) -> bytes:
        buf = bytearray()
        while len(buf) < n and time.monotonic() < deadline:
            buf += self.port.read(n - len(buf))
        if len(buf) < n:
            raise Dwm1001Error(f"TLV answer timed out: wanted {n} bytes, got {bytes(buf).hex(' ')!r}")
        return bytes(buf)

    def loc_get(self) -> LocationReport:
        """Send ``dwm_loc_get`` and decode the answer (positions in metres, module frame)."""
        self.port.reset_input_buffer()
        self.port.write(TLV_LOC_GET)
        deadline = time.monotonic() + self.timeout_s
        frame = bytearray()
        # error TLV, then position TLV, then one distances TLV
        for _ in range(3):
            hdr = self._read_exact(2, deadline)
            frame += hdr + self._read_exact(hdr[1], deadline)
            if hdr[0] == TLV_ERR and frame[-1] != 0:
                break
        rep = parse_loc_get_response(bytes(frame))
        return LocationReport(rep.ranges, rep.position, rep.quality, t_s=time.monotonic())
