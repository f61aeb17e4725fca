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

That minute lets a recorded frame be replayed once to an end that has just started, unless the end keeps its signing
state across restarts, as the signing guide asks: `signing_state()` / `restore_signing_state()` give and take it
(our own timestamp and the last accepted timestamp of each stream: the state pymavlink keeps), and
`save_signing_state()` / `load_signing_state()` keep it in a file.
"""

from __future__ import annotations

import json
import logging
import os
import string
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.port import Port
from firmware_bridge.tlog import TlogWriter

logger = logging.getLogger(__name__)

SIGNING_KEY_BYTES = 32
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch
_SIGNATURE_BLOCK = 13  # link id (1), timestamp (6), signature (6)
_TIMESTAMP_MAX = 2**48 - 1
_NEW_STREAM_WINDOW = 6_000_000  # pymavlink: a new stream may be one minute (in 10 µs units) behind our timestamp
# 8-bit sequence numbers cannot tell loss from a restart after a silence (they restart at 0 with the sender, and at
# the board's ~100 frames/s they wrap in 2.6 s), so after this long without a good frame from a source its next frame
# starts a new count: a silence is an outage or a restart (which the heartbeat timeouts report), not frame loss.
SEQUENCE_RESTART_SILENCE_S = 2.0


class SigningKeyError(ValueError):
    """A signing key file is missing or does not hold 64 hexadecimal digits (32 bytes).

    Attributes: path (the file), reason (what is wrong with it).
    """

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"signing key file {str(path)!r}: {reason}")
        self.path, self.reason = str(path), reason


class SigningStateError(ValueError):
    """A signing state file cannot be read or does not hold a signing state. Attributes: path, reason."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"signing state file {str(path)!r}: {reason}")
        self.path, self.reason = str(path), reason


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret from a key file: one line of 64 hexadecimal digits (`secrets.token_hex(32)`)."""
    try:
        text = Path(path).read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(path, f"cannot read: {exc}") from exc
    lines = text.split()
    if len(lines) > 1 and all(c in string.hexdigits for c in "".join(lines)):
        raise SigningKeyError(path, f"the key is split over {len(lines)} lines or words; expected one line of "
                                    f"{2 * SIGNING_KEY_BYTES} hex digits")  # fmt: skip
    if not text or any(c not in string.hexdigits for c in text):
        raise SigningKeyError(path, "not hexadecimal (expected 64 hex digits)")
    if len(text) != 2 * SIGNING_KEY_BYTES:
        raise SigningKeyError(path, f"wrong length: expected {2 * SIGNING_KEY_BYTES} hex digits, got {len(text)}")
    return bytes.fromhex(text)


@dataclass(frozen=True)
class SigningState:
    """What one signing end keeps across restarts (the state pymavlink's MAVLinkSigning holds besides the key).

    Attributes:
        timestamp: our signing timestamp (10 µs units since 2015-01-01 UTC; pymavlink raises it to every accepted
            frame's timestamp).
        streams: per stream (link id, system id, component id), the timestamp of the last frame accepted from it.
        closed: written by a clean stop, after the last frame was accepted (the file is then exact); a state saved
            while running may miss the frames accepted since, so it is restored with a margin.
    """

    timestamp: int = 0
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    closed: bool = False


def load_signing_state(path: str | Path) -> SigningState | None:
    """The signing state saved in a file by `save_signing_state`; None when there is no file yet."""
    p = Path(path)
    if not p.exists():
        return None
    try:
        data = json.loads(p.read_text(encoding="ascii"))
        streams = {(int(s["link_id"]), int(s["system"]), int(s["component"])): int(s["timestamp"])
                   for s in data["streams"]}  # fmt: skip
        state = SigningState(int(data["timestamp"]), streams, data.get("closed", False) is True)
    except OSError as exc:
        raise SigningStateError(path, f"cannot read: {exc.strerror or exc}") from exc
    except (UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise SigningStateError(path, f"not a signing state file ({type(exc).__name__}: {exc})") from exc
    ids_ok = all(0 <= v <= 255 for key in state.streams for v in key)
    stamps = [state.timestamp, *state.streams.values()]
    if not (ids_ok and all(0 <= t <= _TIMESTAMP_MAX for t in stamps)):
        raise SigningStateError(path, "not a signing state file (ids or timestamps out of range)")
    return state


def save_signing_state(path: str | Path, state: SigningState) -> None:
    """Write the signing state to a file atomically: written beside it, then renamed onto it (os.replace), so a
    crash mid-write leaves the previous state. Raises OSError."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    streams = [{"link_id": k[0], "system": k[1], "component": k[2], "timestamp": t}
               for k, t in sorted(state.streams.items())]  # fmt: skip
    try:
        with open(tmp, "w", encoding="ascii") as f:
            json.dump({"timestamp": state.timestamp, "streams": streams, "closed": state.closed}, f)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)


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
        lost_frames: gaps in the 8-bit sequence numbers of good frames, per source (counted modulo 256); a gap across
            a silence of SEQUENCE_RESTART_SILENCE_S or more is not counted (a restarted or reconnected peer).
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
            stale_new = previous is None and timestamp + _NEW_STREAM_WINDOW < self.signing.timestamp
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
            raise ValueError(f"signing key of {len(signing_key)} bytes, expected {SIGNING_KEY_BYTES}")
        self.counters = LinkCounters() if counters is None else counters
        self.system_id, self.component_id = system_id, component_id
        self.signing_key = signing_key
        self.port = port
        self.tlog: TlogWriter | None = None  # when set: every frame sent and every good frame received is logged
        self.mav = self._new_parser(seq=0, timestamp=0)
        self._last_seq: dict[tuple[int, int], tuple[int, float]] = {}  # source -> (seq, when) of its last frame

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

    def signing_state(self) -> SigningState:
        """Our signing timestamp and the last accepted timestamp of each stream, to keep across restarts."""
        return SigningState(self.mav.signing.timestamp, dict(self.mav.signing.stream_timestamps))

    def restore_signing_state(self, state: SigningState, margin_s: float = 0.0) -> None:
        """Continue from a saved signing state (the signing guide: start from the larger of the clock and the saved
        timestamp): a frame at or before a stream's saved timestamp is then a replay, however recent.

        margin_s: how much later than saved each stream resumes. A state saved every P seconds misses what was
        accepted in the last P seconds before a crash (SIGKILL, power loss); with margin_s >= P those frames are
        refused too, at the cost of refusing the sender's own new frames for at most margin_s after a restart
        quicker than that."""
        if self.signing_key is None:
            raise ValueError("restore_signing_state: this endpoint has no signing key")
        signing = self.mav.signing
        signing.timestamp = max(signing.timestamp, state.timestamp)
        margin = round(margin_s * 100_000)  # signing timestamps count 10 µs
        for stream, timestamp in state.streams.items():
            signing.stream_timestamps[stream] = max(signing.stream_timestamps.get(stream, -1), timestamp + margin)

    def send(self, msg: mavlink2.MAVLink_message) -> bool:
        """Frame, sign and write one message; False when the port dropped it. Raises PortError."""
        if self.signing_key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.tlog is not None:
            self.tlog.write(bytes(buf))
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
        now = time.monotonic()
        good = []
        for msg in self.mav.parse_buffer(data) or []:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self._count_bad(msg)
            elif isinstance(msg, mavlink2.MAVLink_unknown):
                self.counters.unknown_messages += 1
            elif msg.get_msgbuf()[0] != mavlink2.PROTOCOL_MARKER_V2:
                self.counters.mavlink1_frames += 1
            else:
                self._count_good(msg, now)
                good.append(msg)
                if self.tlog is not None:
                    self.tlog.write(bytes(msg.get_msgbuf()))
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

    def _count_good(self, msg: mavlink2.MAVLink_message, now: float) -> None:
        self.counters.frames_received += 1
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(source)
        if last is not None and now - last[1] < SEQUENCE_RESTART_SILENCE_S:
            self.counters.lost_frames += (seq - last[0] - 1) % 256
        self._last_seq[source] = (seq, now)
