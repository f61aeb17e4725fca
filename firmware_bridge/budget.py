"""The link's byte budget: what the board and the runtime send, in bytes per second, against what a UART carries.

    for row in link_budget(SensorProfile.SIMULATION, signed=True):
        print(row.direction, row.message, row.frame_bytes, row.per_s, row.bytes_per_s)

Each message counts at its largest: the MAVLink 2 frame with its whole payload (the wire may truncate trailing
zero bytes; a budget must not count on it), 10 header and 2 CRC bytes, and 13 signature bytes when signed. The
rates are the board's (`BoardConfig`: telemetry sets, HEARTBEAT, SYS_STATUS and AUTOPILOT_VERSION, the
STATUSTEXT limit at its full rate) and the runtime's (a command per control step, a HEARTBEAT a second). A UART
of `baud` carries baud / 10 bytes a second (8N1). docs/link.md holds the table this prints (`auv-bench-link`).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from firmware_bridge.messages import SensorProfile

HEADER_BYTES, CRC_BYTES, SIGNATURE_BYTES = 10, 2, 13
UART_BITS_PER_BYTE = 10  # start bit, 8 data bits, stop bit


@dataclass(frozen=True)
class BudgetRow:
    direction: str  # "board -> runtime" or "runtime -> board"
    message: str
    frame_bytes: int
    per_s: float

    @property
    def bytes_per_s(self) -> float:
        return self.frame_bytes * self.per_s


def frame_bytes(message: type[mavlink2.MAVLink_message], signed: bool) -> int:
    """The largest MAVLink 2 frame of a message type."""
    return HEADER_BYTES + message.unpacker.size + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)


def link_budget(profile: SensorProfile, signed: bool, telemetry_rate_hz: float = 20.0, heartbeat_period_s: float = 1.0,
                status_period_s: float = 1.0, statustext_per_s: float = 5.0,
                control_rate_hz: float = 1.0, dvl_rate_hz: float = 5.0) -> list[BudgetRow]:  # fmt: skip
    """Every message of the link with its frame size and rate (defaults: the board's and the runtime's)."""
    m = mavlink2
    telemetry = [m.MAVLink_attitude_message, m.MAVLink_highres_imu_message, m.MAVLink_scaled_pressure_message]
    if profile is SensorProfile.SIMULATION:
        telemetry.append(m.MAVLink_odometry_message)
    board = [(t, telemetry_rate_hz) for t in telemetry]
    if profile is SensorProfile.DVL:  # at the DVL's rate (at most the telemetry's: one a set)
        board.append((m.MAVLink_local_position_ned_message, min(dvl_rate_hz, telemetry_rate_hz)))
    board += [
        (m.MAVLink_servo_output_raw_message, telemetry_rate_hz),
        (m.MAVLink_heartbeat_message, 1.0 / heartbeat_period_s),
        (m.MAVLink_sys_status_message, 1.0 / status_period_s),
        (m.MAVLink_autopilot_version_message, 1.0 / status_period_s),
        (m.MAVLink_statustext_message, statustext_per_s),
    ]
    runtime = [(m.MAVLink_set_actuator_control_target_message, control_rate_hz), (m.MAVLink_heartbeat_message, 1.0)]
    rows = [BudgetRow("board -> runtime", t.msgname, frame_bytes(t, signed), r) for t, r in board]
    return rows + [BudgetRow("runtime -> board", t.msgname, frame_bytes(t, signed), r) for t, r in runtime]


def line_bytes_per_s(baud: int) -> float:
    """What a UART of `baud` carries, bytes a second (8N1)."""
    return baud / UART_BITS_PER_BYTE


BUDGET_PROFILES = (SensorProfile.FIELD, SensorProfile.DVL, SensorProfile.SIMULATION)


def budget_table(baud: int = 115200) -> str:
    """The Markdown table of docs/link.md: bytes a second per message, per profile, unsigned and signed, and the
    share of the line each direction takes at `baud`."""
    line = line_bytes_per_s(baud)
    names = [p.name.lower() for p in BUDGET_PROFILES]
    lines = ["| direction | message | frame bytes (signed) | per second | "
             + " | ".join(f"{n} B/s (signed)" for n in names) + " |", "|---|---|---|---|" + "---|" * len(names)]
    budgets = [(link_budget(p, False), link_budget(p, True)) for p in BUDGET_PROFILES]
    order: list[tuple[str, str]] = []
    for unsigned, _ in budgets:  # each profile's messages in its order, one a profile adds after its predecessor
        at = 0
        for r in unsigned:
            key = (r.direction, r.message)
            if key in order:
                at = order.index(key) + 1
            else:
                order.insert(at, key)
                at += 1
    for direction, message in order:
        cells, frame, per_s = [], "", ""
        for unsigned, signed in budgets:
            u = next((r for r in unsigned if (r.direction, r.message) == (direction, message)), None)
            sg = next((r for r in signed if (r.direction, r.message) == (direction, message)), None)
            if u is None or sg is None:
                cells.append("—")
                continue
            frame, per_s = f"{u.frame_bytes} ({sg.frame_bytes})", f"{u.per_s:g}"
            cells.append(f"{u.bytes_per_s:.0f} ({sg.bytes_per_s:.0f})")
        lines.append(f"| {direction} | {message} | {frame} | {per_s} | " + " | ".join(cells) + " |")
    for direction in ("board -> runtime", "runtime -> board"):
        cells = []
        for unsigned, signed in budgets:
            tu, ts = (sum(r.bytes_per_s for r in rows if r.direction == direction) for rows in (unsigned, signed))
            cells.append(f"{tu:.0f} = {100 * tu / line:.0f} % ({ts:.0f} = {100 * ts / line:.0f} %)")
        lines.append(f"| **{direction}, total** | at {baud} baud ({line:.0f} B/s) | | | " + " | ".join(cells) + " |")
    return "\n".join(lines)
