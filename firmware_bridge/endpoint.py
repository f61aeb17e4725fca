"""One end of the MAVLink 2 link: pymavlink framing, CRC and signing over a Port, with link statistics.

pymavlink does all framing, CRC and signing; this module counts what it rejects. Two edges of pymavlink 2.4 are
handled here:
- `MAVLink.check_signature` stores a frame's signing timestamp before it compares the signature, so one badly
  signed frame with a timestamp far ahead would make every later good frame look like a replay. The subclass
  below puts the stream timestamp back when the signature is wrong.
- pymavlink counts CRC errors, bad signatures and stray bytes all as `total_receive_errors`; the reason string of
  its BAD_DATA message tells them apart.

Signing (MAVLink 2, https://mavlink.io/en/guide/message_signing.html): a 32-byte shared secret; a frame is accepted
when its SHA-256 signature matches and its 48-bit timestamp (10 µs units since 2015-01-01 UTC) is newer than the
last one of the same stream (link id, system, component); a new stream may be at most one minute behind our own
timestamp (pymavlink's rule). Unsigned frames are rejected when a key is set.
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.port import Port

logger = logging.getLogger(__name__)

SIGNING_KEY_BYTES = 32
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch
_SIGNATURE_BLOCK = 13  # link id (1), timestamp (6), signature (6)


class SigningKeyError(ValueError):
    """A signing key file is missing or does not hold 64 hexadecimal digits (32 bytes)."""


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret from a key file: one line of 64 hexadecimal digits (`secrets.token_hex(32)`)."""
    try:
        text = Path(path).read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"signing key file {str(path)!r}: cannot read: {exc}") from exc
    try:
        key = bytes.fromhex(text)
    except ValueError as exc:
        raise SigningKeyError(f"signing key file {str(path)!r}: not hexadecimal") from exc
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(
            f"signing key file {str(path)!r}: {len(key)} bytes, expected {SIGNING_KEY_BYTES} (64 hex digits)"
        )
    return key


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp of the wall clock (the protocol defines it on UTC, hence time.time())."""
    return int(max(0.0, time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass
class LinkCounters:
    """Running totals of one end of the link (frames are MAVLink frames).

    Attributes:
        frames_sent, bytes_sent: what we wrote; tx_dropped: frames the port had no room for.
        frames_received, bytes_received: good frames and all bytes read.
        crc_errors: frames that failed the CRC. framing_errors: stray bytes and malformed frames (runs of garbage
            count once). unknown_messages: frames of message ids outside `common` (their CRC cannot be checked).
        mavlink1_frames: MAVLink 1 frames, ignored. unsigned_rejected, bad_signature, replayed: signing rejections.
        lost_frames: gaps in the 8-bit sequence numbers of good frames, per source (counted modulo 256).
    """

    frames_sent: int = 0
    bytes_sent: int = 0
    tx_dropped: int = 0
    frames_received: int = 0
    bytes_received: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    unknown_messages: int = 0
    mavlink1_frames: int = 0
    unsigned_rejected: int = 0
    bad_signature: int = 0
    replayed: int = 0
    lost_frames: int = 0

    @property
    def signature_rejected(self) -> int:
        return self.unsigned_rejected + self.bad_signature + self.replayed

    @property
    def loss_rate(self) -> float:
        """Fraction of the peer's frames that did not arrive intact (from sequence gaps)."""
        total = self.frames_received + self.lost_frames
        return self.lost_frames / total if total else 0.0


class _MAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink with replay and bad-signature rejections told apart and the stream timestamp guarded."""

    def __init__(self, counters: LinkCounters, system_id: int, component_id: int) -> None:
        super().__init__(None, system_id, component_id)
        self.counters = counters
        self.robust_parsing = True

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        stream = (msgbuf[-_SIGNATURE_BLOCK], srcSystem, srcComponent)
        previous = self.signing.stream_timestamps.get(stream)
        ok = bool(super().check_signature(msgbuf, srcSystem, srcComponent))
        if not ok:
            low, high = struct.unpack("<IH", msgbuf[-12:-6])
            timestamp = low + (high << 32)
            stale_stream = previous is not None and timestamp <= previous
            stale_new = previous is None and timestamp + 6_000_000 < self.signing.timestamp
            if stale_stream or stale_new:
                self.counters.replayed += 1
            else:
                self.counters.bad_signature += 1
            if previous is None:
                self.signing.stream_timestamps.pop(stream, None)
            else:
                self.signing.stream_timestamps[stream] = previous
        return ok


class MavEndpoint:
    """MAVLink 2 over a Port: send messages, receive good ones, count the rest.

    Args:
        port: the byte stream.
        system_id, component_id: our MAVLink address.
        signing_key: 32-byte shared secret; when given, outgoing frames are signed and only validly signed frames
            are accepted.
        counters: where to count (kept across reconnections by the caller), new ones by default.
    """

    def __init__(
        self,
        port: Port,
        system_id: int,
        component_id: int,
        signing_key: bytes | None = None,
        counters: LinkCounters | None = None,
    ) -> None:
        if signing_key is not None and len(signing_key) != SIGNING_KEY_BYTES:
            raise SigningKeyError(f"signing key of {len(signing_key)} bytes, expected {SIGNING_KEY_BYTES}")
        self.counters = LinkCounters() if counters is None else counters
        self.system_id, self.component_id = system_id, component_id
        self.signing_key = signing_key
        self.port = port
        self.mav = self._new_parser(seq=0, timestamp=0)
        self._last_seq: dict[tuple[int, int], int] = {}

    def _new_parser(self, seq: int, timestamp: int) -> _MAVLink:
        mav = _MAVLink(self.counters, self.system_id, self.component_id)
        mav.seq = seq
        if self.signing_key is not None:
            mav.signing.secret_key = self.signing_key
            mav.signing.sign_outgoing = True
            mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
            mav.signing.timestamp = max(timestamp, signing_timestamp_now())
        return mav

    def reattach(self, port: Port) -> None:
        """Continue on a new port (after a reconnect): fresh parser, same counters, sequence and signing clock.

        The peers' stream timestamps are kept: a fresh parser would take any frame up to a minute old as a new
        stream, so a recorded command could be replayed right after a reconnect.
        """
        streams = dict(self.mav.signing.stream_timestamps)
        self.port = port
        self.mav = self._new_parser(self.mav.seq, self.mav.signing.timestamp)
        self.mav.signing.stream_timestamps.update(streams)
        self._last_seq.clear()

    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Frame, sign and write one message; False when the port dropped it. Raises PortError."""
        if self.signing_key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if not self.port.write(bytes(buf)):
            self.counters.tx_dropped += 1
            return False
        self.counters.frames_sent += 1
        self.counters.bytes_sent += len(buf)
        return True

    def receive(self, max_wait_s: float) -> list[mavlink2.MAVLink_message]:
        """Good MAVLink 2 messages from what the port has (waiting at most max_wait_s). Raises PortError."""
        data = self.port.read(max_wait_s)
        if not data:
            return []
        self.counters.bytes_received += len(data)
        good = []
        for msg in self.mav.parse_buffer(data) or []:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self._count_bad(msg)
            elif isinstance(msg, mavlink2.MAVLink_unknown):
                self.counters.unknown_messages += 1
            elif msg.get_msgbuf()[0] != mavlink2.PROTOCOL_MARKER_V2:
                self.counters.mavlink1_frames += 1
            else:
                self._count_good(msg)
                good.append(msg)
        return good

    def _count_bad(self, msg: mavlink2.MAVLink_bad_data) -> None:
        reason = str(msg.reason)
        if "CRC" in reason:
            self.counters.crc_errors += 1
        elif reason == "Invalid signature":
            signed = len(msg.data) > 2 and msg.data[0] == mavlink2.PROTOCOL_MARKER_V2 and msg.data[2] & 1
            if not signed:
                self.counters.unsigned_rejected += 1
            # signed frames were counted as replayed or bad_signature by _MAVLink.check_signature
        else:
            self.counters.framing_errors += 1

    def _count_good(self, msg: mavlink2.MAVLink_message) -> None:
        self.counters.frames_received += 1
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(source)
        if last is not None:
            self.counters.lost_frames += (seq - last - 1) % 256
        self._last_seq[source] = seq
