"""The serial link: MAVLink 2 frames over a byte stream (pyserial port or pseudo-terminal).

:class:`FrameParser` turns bytes into messages and never raises on a bad byte stream: frames with a
wrong CRC (or otherwise undecodable) are counted and dropped, never returned. :class:`Link` adds the
stream, sending, statistics and the ``.tlog`` of every message in and out.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, BinaryIO, Protocol

from ctrlbox.hw import dialect

HOST_SYSTEM_ID = 255  # ground-station range, as MAVLink convention has it
DEVICE_SYSTEM_ID = 1
COMPONENT_ID = 1
PROTOCOL_VERSION = 1  # of hw/furuta.xml: FURUTA_CONFIG.protocol_version (device.h has it too)
MAVLINK_WIRE_VERSION = 3  # a heartbeat's mavlink_version: MAVLink's, not the dialect's


def heartbeat(module: Any, status: int = 0) -> Any:
    """The heartbeat both ends send (hw/PROTOCOL.md), by the generated enums' names: a generic
    system, no autopilot, active; ``status`` (the device's FURUTA_STATUS flags, the host 0) in
    ``custom_mode``."""
    return module.MAVLink_heartbeat_message(
        module.MAV_TYPE_GENERIC,
        module.MAV_AUTOPILOT_INVALID,
        0,  # base_mode: no MAV_MODE_FLAG applies
        status,
        module.MAV_STATE_ACTIVE,
        MAVLINK_WIRE_VERSION,
    )


class Stream(Protocol):
    """What a link needs from its transport (pyserial's ``Serial`` has all of it)."""

    def fileno(self) -> int: ...

    def read(self, size: int) -> bytes: ...

    def write(self, data: bytes) -> int | None: ...

    def close(self) -> None: ...


class FdStream:
    """A raw file descriptor as a stream (the emulator's side of a pseudo-terminal)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        os.set_blocking(fd, False)

    def fileno(self) -> int:
        return self.fd

    def read(self, size: int) -> bytes:
        try:
            return os.read(self.fd, size)
        except BlockingIOError:
            return b""

    def write(self, data: bytes) -> int:
        view, written = memoryview(data), 0
        while written < len(data):
            try:
                written += os.write(self.fd, view[written:])
            except BlockingIOError:
                select.select([], [self.fd], [], 0.01)
        return written

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class LinkStats:
    """Counters of a link (both directions)."""

    received: int = 0  # valid messages decoded
    sent: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    crc_errors: int = 0  # frames dropped: bad CRC or undecodable
    seq_gaps: int = 0  # messages missing by the MAVLink sequence number of the sender

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class FrameParser:
    """MAVLink 2 bytes in, valid messages out; never raises on bad input.

    Framing is done here rather than by pymavlink's parser, which skips a bad frame's whole
    declared length: a corrupted length byte would swallow the frames after it. Here a frame is
    taken only when its header is plausible (a known message id, a payload no longer than that
    message's, no unknown incompatibility flag) and pymavlink's ``decode`` accepts its CRC;
    otherwise the parser drops one byte and looks for the next start marker, so every intact frame
    after a damaged one is recovered.
    """

    STX = 0xFD  # MAVLink 2 start marker
    HEADER = 10  # marker, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
    SIGNATURE = 13
    INCOMPAT_SIGNED = 0x01

    def __init__(self, stats: LinkStats | None = None) -> None:
        self.module = dialect.load()
        self.stats = stats or LinkStats()
        self._mav = self.module.MAVLink(None)
        self._buf = bytearray()
        self._last_seq: dict[tuple[int, int], int] = {}
        # Longest payload of each known message: MAVLink 2 senders only ever trim payloads.
        self._max_len = {mid: cls.unpacker.size for mid, cls in self.module.mavlink_map.items()}

    def feed(self, data: bytes) -> list[Any]:
        """Messages completed by ``data`` (CRC-checked); bad frames are counted and dropped."""
        self.stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        good = []
        while buf:
            start = buf.find(self.STX)
            if start != 0:  # stray bytes before the next marker (or no marker at all)
                self.stats.crc_errors += 1
                del buf[: start if start > 0 else len(buf)]
                continue
            if len(buf) < self.HEADER:
                break
            length, incompat = buf[1], buf[2]
            msg_id = buf[7] | buf[8] << 8 | buf[9] << 16
            if (
                msg_id not in self._max_len
                or length > self._max_len[msg_id]
                or incompat & ~self.INCOMPAT_SIGNED
            ):
                self._skip_one_byte(buf)
                continue
            size = self.HEADER + length + 2
            if incompat & self.INCOMPAT_SIGNED:
                size += self.SIGNATURE
            if len(buf) < size:
                break  # wait for the rest of the frame
            try:
                msg = self._mav.decode(bytearray(buf[:size]))
            except Exception:  # bad CRC (or undecodable): resynchronize from the next byte
                self._skip_one_byte(buf)
                continue
            del buf[:size]
            self._count_sequence(msg)
            good.append(msg)
        self.stats.received += len(good)
        return good

    def _skip_one_byte(self, buf: bytearray) -> None:
        self.stats.crc_errors += 1
        del buf[0]
        # The bytes up to the next marker belong to the bad frame: one error, not one per byte.
        nxt = buf.find(self.STX)
        del buf[: nxt if nxt >= 0 else len(buf)]

    def _count_sequence(self, msg: Any) -> None:
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        last = self._last_seq.get(key)
        if last is not None:
            self.stats.seq_gaps += (msg.get_seq() - last - 1) % 256
        self._last_seq[key] = msg.get_seq()


class TlogWriter:
    """Appends messages to a ``.tlog``: each record is the 8-byte big-endian time in µs since the
    Unix epoch followed by the raw MAVLink frame, the form pymavlink's tools read."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # "xb": one log per run; never append a second session to an old log.
        try:
            self._file: BinaryIO = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        except FileExistsError:
            raise FileExistsError(
                f"{self.path} exists: choose another --target-option tlog=PATH (one log per run), "
                "or remove it"
            ) from None

    def write(self, frame: bytes, time_us: int | None = None) -> None:
        stamp = time_us if time_us is not None else time.time_ns() // 1000
        self._file.write(stamp.to_bytes(8, "big") + frame)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()


class Link:
    """A MAVLink 2 link over a stream, with statistics and an optional ``.tlog``.

    Parameters
    ----------
    stream : the transport (see :class:`Stream`); :meth:`open` opens a serial port.
    system_id : this end's MAVLink system id (host 255, device 1).
    tlog : write every message sent and received to this ``.tlog``.
    """

    def __init__(
        self,
        stream: Stream,
        system_id: int = HOST_SYSTEM_ID,
        component_id: int = COMPONENT_ID,
        tlog: str | Path | None = None,
    ) -> None:
        self.stream = stream
        self.module = dialect.load()
        self.stats = LinkStats()
        self.parser = FrameParser(self.stats)
        self.mav = self.module.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        try:
            self.tlog = TlogWriter(tlog) if tlog is not None else None
        except OSError:
            stream.close()  # do not leave the port open behind a refused log
            raise
        self.closed = False

    @classmethod
    def open(cls, port: str, baud: int = 921600, **kwargs: Any) -> Link:
        """Open a serial port (a device path, or a pseudo-terminal of ``ctrlbox emulate``)."""
        import serial

        try:
            stream = serial.Serial(port, baudrate=baud, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError) as exc:
            raise ConnectionError(f"cannot open {port}: {exc}") from exc
        return cls(stream, **kwargs)

    def send(self, msg: Any) -> None:
        """Encode ``msg`` (a message of the dialect), write it, log it.

        Raises ConnectionError when the other end has gone (as :meth:`poll` does).
        """
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256  # as MAVLink.send does: pack() does not count
        try:
            self.stream.write(frame)
        except (OSError, ValueError) as exc:  # pyserial: SerialException (an OSError), EIO
            raise ConnectionError(f"link lost: {exc}") from exc
        self.stats.sent += 1
        self.stats.bytes_out += len(frame)
        if self.tlog is not None:
            self.tlog.write(frame)

    def poll(self, timeout: float = 0.0) -> list[Any]:
        """Messages that arrived, waiting up to ``timeout`` seconds for the first bytes.

        Raises ConnectionError when the other end has gone (hang-up, closed port).
        """
        try:
            ready, _, _ = select.select([self.stream.fileno()], [], [], max(timeout, 0.0))
            if not ready:
                return []
            data = self.stream.read(65536)
        except (OSError, ValueError) as exc:
            raise ConnectionError(f"link lost: {exc}") from exc
        if not data:
            # select() said readable but nothing came: the other end hung up.
            raise ConnectionError("link lost: the other end closed the connection")
        messages = self.parser.feed(data)
        if self.tlog is not None:
            for msg in messages:
                self.tlog.write(msg.get_msgbuf())
        return messages

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if self.tlog is not None:
            self.tlog.close()
        with contextlib.suppress(OSError):
            self.stream.close()


class DeviceFaultError(Exception):
    """The device reported a fault (FURUTA_FAULT); the message is its code and text."""


class Inbox:
    """What the host reads from a device over ``link``: its states in the order they arrived,
    its faults (raised as :class:`DeviceFaultError`), and its word that it fell behind real time
    (FURUTA_STATUS_BEHIND on its last state or heartbeat: :attr:`behind`).

    :meth:`exchange` is the host's side of one control step on the wire: the step's messages
    out, then the device's next state in.
    """

    def __init__(self, link: Link) -> None:
        self.link = link
        self.module = link.module
        self.queue: list[Any] = []  # states read from the link, not taken yet
        self.behind = False
        self.behind_states = 0  # states that carried FURUTA_STATUS_BEHIND

    def take(self, messages: list[Any]) -> None:
        """Queue the states of ``messages`` and note the device's status; a fault raises."""
        for msg in messages:
            kind = msg.get_type()
            if kind == "FURUTA_STATE":
                self.behind = bool(msg.status & self.module.FURUTA_STATUS_BEHIND)
                self.behind_states += self.behind
                self.queue.append(msg)
            elif kind == "HEARTBEAT" and msg.get_srcSystem() == DEVICE_SYSTEM_ID:
                self.behind = bool(msg.custom_mode & self.module.FURUTA_STATUS_BEHIND)
            elif kind == "FURUTA_FAULT":
                raise DeviceFaultError(f"device fault {msg.code}: {msg.text}")

    def next_state(self, timeout: float) -> Any:
        """The oldest unread FURUTA_STATE, waiting up to ``timeout`` s; None if none came.

        The link is always read once more at the deadline: a host that was itself stalled past
        it finds the states that arrived meanwhile, instead of calling the device silent.
        Raises ConnectionError (link lost) and :class:`DeviceFaultError`.
        """
        deadline = time.monotonic() + timeout
        while True:
            if self.queue:
                return self.queue.pop(0)
            remaining = deadline - time.monotonic()
            self.take(self.link.poll(max(remaining, 0.0)))
            if not self.queue and remaining <= 0:
                return None

    def exchange(self, out: list[Any], timeout: float) -> list[Any]:
        """Send ``out``, then wait up to ``timeout`` s for the device's next state; return it
        with the states that queued behind it (oldest first: more than one when the host fell
        behind), or ``[]`` when none came."""
        for msg in out:
            self.link.send(msg)
        first = self.next_state(timeout)
        if first is None:
            return []
        states, self.queue = [first, *self.queue], []
        return states

    def drop_unread(self) -> None:
        """Read what waits on the link and drop its states (faults still raise)."""
        while messages := self.link.poll(0.0):
            self.take(messages)
        self.queue = []
