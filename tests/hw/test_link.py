"""The serial link: a Link pair over a real pseudo-terminal, the ``.tlog`` it writes as
pymavlink's tools read it, and PROTOCOL.md's bytes against the code (the parser alone:
test_frame_parser.py)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tty
from pathlib import Path

import numpy as np
import pytest
from hwtools import MAV, encode
from pymavlink.generator.mavcrc import x25crc

import ctrlbox.hw
from ctrlbox.hw import dialect
from ctrlbox.hw.link import DEVICE_SYSTEM_ID, FdStream, Link
from ctrlbox.hw.tlog import read_tlog


# --------------------------------------------------------------------- a Link pair over a pty
@pytest.fixture
def pty_pair(tmp_path):
    """(device, host): device on the master side of a raw pty, host opened by the slave's name."""
    master, slave = os.openpty()
    tty.setraw(slave)
    device = Link(FdStream(master), system_id=DEVICE_SYSTEM_ID)
    host = Link.open(os.ttyname(slave), tlog=tmp_path / "host.tlog")
    os.close(slave)  # the host holds its own descriptor; the hang-up must not wait for ours
    yield device, host
    host.close()
    device.close()


def poll_until(link: Link, count: int, timeout: float = 5.0) -> list:
    import time

    got, deadline = [], time.monotonic() + timeout
    while len(got) < count and time.monotonic() < deadline:
        got += link.poll(0.1)
    return got


def test_link_pair_over_a_pty_both_ways(pty_pair) -> None:
    device, host = pty_pair
    host.send(MAV.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3))
    (beat,) = poll_until(device, 1)
    assert beat.get_type() == "HEARTBEAT" and beat.get_srcSystem() == 255
    states = [MAV.MAVLink_furuta_state_message(4000 * i, i, i, -i, i, 0.25, 1) for i in range(300)]
    for msg in states:
        device.send(msg)
    got = poll_until(host, len(states))
    assert [m.seq for m in got] == list(range(300))
    assert {m.get_srcSystem() for m in got} == {DEVICE_SYSTEM_ID}
    assert got[7].theta_counts == 7 and got[7].alpha_counts == -7 and got[7].voltage == 0.25
    assert host.stats.received == 300 == device.stats.sent
    wire = sum(len(f) for f in encode(states))  # (payloads lose trailing zero bytes)
    assert host.stats.bytes_in == device.stats.bytes_out == wire
    assert host.stats.crc_errors == host.stats.seq_gaps == 0
    assert device.stats.received == 1 == host.stats.sent


def test_poll_and_send_raise_connection_error_after_hang_up(pty_pair) -> None:
    device, host = pty_pair
    device.send(MAV.MAVLink_furuta_state_message(0, 0, 0, 0, 0, 0.0, 0))
    assert len(poll_until(host, 1)) == 1
    device.stream.close()
    device.closed = True
    for _ in range(3):  # and again: a closed link keeps saying so, never anything else
        with pytest.raises(ConnectionError):
            host.poll(0.5)
    with pytest.raises(ConnectionError):
        host.send(MAV.MAVLink_furuta_command_message(1, 0.0, 0))


def test_device_side_sees_the_host_hang_up(pty_pair) -> None:
    device, host = pty_pair
    host.close()
    with pytest.raises(ConnectionError):
        device.poll(0.5)


def test_open_a_missing_port_is_a_connection_error(tmp_path) -> None:
    with pytest.raises(ConnectionError, match="cannot open"):
        Link.open(str(tmp_path / "ttyNONE"))


# --------------------------------------------------------------------- the .tlog, by pymavlink
@pytest.fixture
def commanded_tlog(pty_pair, tmp_path) -> tuple[Path, list[tuple[int, float, int]]]:
    """A .tlog of a host that answered 40 states with 40 commands, and the commands sent."""
    device, host = pty_pair
    sent = []
    for i in range(40):
        device.send(MAV.MAVLink_furuta_state_message(4000 * i, i, 3 * i, -i, i, 0.0, 1))
        assert len(poll_until(host, 1)) == 1
        sent.append((i + 1, float(np.float32(0.1 * i - 2.0)), int(i < 39)))
        host.send(MAV.MAVLink_furuta_command_message(*sent[-1]))
    assert len(poll_until(device, 40)) == 40
    host.close()
    return tmp_path / "host.tlog", sent


def test_tlog_holds_every_command_sent(commanded_tlog, monkeypatch) -> None:
    path, sent = commanded_tlog
    data = read_tlog(path)
    got = list(zip(data.command_seq, data.command_voltage, data.command_enable, strict=True))
    assert got == sent
    assert list(data.state_seq) == list(range(40)) and not data.truncated

    from pymavlink import mavutil  # and pymavlink's own reader agrees

    monkeypatch.setenv("MAVLINK20", "1")
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)  # restored after the test
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    monkeypatch.setattr(mavutil, "mavfile_global", mavutil.mavfile_global)
    log = mavutil.mavlink_connection(str(path), dialect=dialect.DIALECT)
    commands = []
    while (msg := log.recv_match(type="FURUTA_COMMAND")) is not None:
        commands.append((msg.seq, msg.voltage, msg.enable))
    log.close()
    assert commands == sent


def test_mavlogdump_prints_the_commands(commanded_tlog, tmp_path, monkeypatch) -> None:
    path, sent = commanded_tlog
    monkeypatch.setenv("CTRLBOX_CACHE", str(tmp_path / "cache"))
    dialect.install_for_pymavlink_tools()  # into the venv's pymavlink, as intended
    script = shutil.which("mavlogdump.py", path=str(Path(sys.executable).parent))
    assert script, "pymavlink's mavlogdump.py is not in the venv's bin"
    done = subprocess.run(
        [sys.executable, script, "--dialect", dialect.DIALECT, "--types", "FURUTA_COMMAND", path],
        env={**os.environ, "MAVLINK20": "1"},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    pattern = re.compile(r"FURUTA_COMMAND \{seq : (\d+), voltage : (\S+), enable : (\d)\}")
    printed = [(int(s), float(v), int(e)) for s, v, e in pattern.findall(done.stdout)]
    assert [(s, e) for s, _, e in printed] == [(s, e) for s, _, e in sent]
    assert np.allclose([v for _, v, _ in printed], [v for _, v, _ in sent], atol=1e-6)


# --------------------------------------------------------------------- PROTOCOL.md against the code
@pytest.fixture(scope="module")
def protocol() -> str:
    return Path(ctrlbox.hw.__file__).with_name("PROTOCOL.md").read_text(encoding="utf-8")


def test_protocol_worked_examples_are_the_bytes_the_code_sends(protocol: str) -> None:
    mav = MAV.MAVLink(None, srcSystem=255, srcComponent=1)  # a fresh host link: packet seq 0
    frames = []
    for msg in (
        MAV.MAVLink_furuta_command_message(1, 1.5, 1),
        MAV.MAVLink_furuta_command_message(2, 0.0, 0),
    ):
        frames.append(bytes(msg.pack(mav)).hex(" ").upper())
        mav.seq += 1
    hex_lines = re.findall(r"^((?:[0-9A-F]{2} )+[0-9A-F]{2})$", protocol, flags=re.MULTILINE)
    assert hex_lines == frames


def crc_extra_by_the_recipe(cls) -> int:
    """PROTOCOL.md's recipe: CRC of the name and the wire-ordered (type, name, array length)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    crc = x25crc((cls.msgname + " ").encode())
    for name in cls.ordered_fieldnames:
        crc.accumulate_str(f"{types[name]} {name} ")
        if lengths[name]:
            crc.accumulate([lengths[name]])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


def test_protocol_lists_each_message_with_its_crc_extra(protocol: str) -> None:
    rows = re.findall(r"^\| (\w+) \| (\d+) \| (\d+) \| (\d+) \|$", protocol, flags=re.MULTILINE)
    expected = [
        (cls.msgname, str(msg_id), str(cls.crc_extra), str(cls.unpacker.size))
        for msg_id, cls in sorted(MAV.mavlink_map.items())
    ]
    assert rows == expected
    assert all(crc_extra_by_the_recipe(cls) == cls.crc_extra for cls in MAV.mavlink_map.values())


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_mavgen_c_library_sends_the_same_bytes(protocol: str, tmp_path) -> None:
    """What PROTOCOL.md tells firmware writers to use produces the worked examples too."""
    from pymavlink.generator import mavgen, mavparse

    xml = tmp_path / "furuta.xml"
    xml.write_bytes(dialect.xml_text())
    opts = mavgen.Opts(str(tmp_path / "c"), wire_protocol=mavparse.PROTOCOL_2_0, language="C")
    assert mavgen.mavgen(opts, [str(xml)])
    (tmp_path / "main.c").write_text(
        '#include <stdio.h>\n#include "furuta/mavlink.h"\n'
        "static void show(float volts, uint32_t seq, uint8_t enable) {\n"
        "  mavlink_message_t m; uint8_t b[MAVLINK_MAX_PACKET_LEN];\n"
        "  mavlink_msg_furuta_command_pack(255, 1, &m, seq, volts, enable);\n"
        "  uint16_t n = mavlink_msg_to_send_buffer(b, &m);\n"
        '  for (uint16_t i = 0; i < n; i++) printf(i ? " %02X" : "%02X", b[i]);\n'
        '  printf("\\n");\n}\n'
        "int main(void) { show(1.5f, 1, 1); show(0.0f, 2, 0); return 0; }\n"
    )
    exe = tmp_path / "main"
    subprocess.run(
        ["gcc", "-I", str(tmp_path / "c"), "-o", str(exe), str(tmp_path / "main.c")], check=True
    )
    printed = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout
    hex_lines = re.findall(r"^((?:[0-9A-F]{2} )+[0-9A-F]{2})$", protocol, flags=re.MULTILINE)
    assert printed.splitlines() == hex_lines


def test_a_tlog_is_never_appended_to(tmp_path):
    import os

    from ctrlbox.hw.link import FdStream, Link

    old = tmp_path / "run.tlog"
    old.write_bytes(b"an earlier run")
    read_end, write_end = os.pipe()
    with pytest.raises(FileExistsError, match="choose another --target-option tlog=PATH"):
        Link(FdStream(write_end), tlog=old)
    assert old.read_bytes() == b"an earlier run"
    with pytest.raises(OSError):  # the refused link closed its stream
        os.write(write_end, b"x")
    os.close(read_end)


def test_the_firmware_names_the_heartbeat_fields_as_the_generated_enums() -> None:
    """device.h's heartbeat fields and protocol version against pymavlink's enums (minimal.xml,
    generated into the dialect) and the host's constants: both ends send the same heartbeat."""
    from ctrlbox.hw import link

    header = (Path(ctrlbox.hw.__file__).parent / "firmware" / "src" / "device.h").read_text()
    defines = dict(re.findall(r"^#define (\w+) (\d+)", header, flags=re.MULTILINE))
    m = dialect.load()
    assert int(defines["PROTOCOL_VERSION"]) == link.PROTOCOL_VERSION
    assert int(defines["HEARTBEAT_MAVLINK_VERSION"]) == link.MAVLINK_WIRE_VERSION == 3
    for name in ("MAV_TYPE_GENERIC", "MAV_AUTOPILOT_INVALID", "MAV_STATE_ACTIVE"):
        assert int(defines[f"HEARTBEAT_{name}"]) == getattr(m, name), name
    beat = link.heartbeat(m, status=m.FURUTA_STATUS_MOTOR_ENABLED)
    assert (beat.type, beat.autopilot, beat.system_status) == (
        m.MAV_TYPE_GENERIC,
        m.MAV_AUTOPILOT_INVALID,
        m.MAV_STATE_ACTIVE,
    )
    assert (beat.custom_mode, beat.base_mode, beat.mavlink_version) == (
        m.FURUTA_STATUS_MOTOR_ENABLED,
        0,
        3,
    )


# --------------------------------------------------------------------- the host's inbox
def test_the_inbox_exchange_sends_then_returns_the_next_state_with_those_queued_behind_it(
    pty_pair,
) -> None:
    import time

    from ctrlbox.hw.link import DeviceFaultError, Inbox

    device, host = pty_pair
    inbox = Inbox(host)
    behind = MAV.FURUTA_STATUS_BEHIND
    for i in range(3):  # three samples waiting (the host fell behind), the last two BEHIND
        status = behind if i else 0
        device.send(MAV.MAVLink_furuta_state_message(4000 * i, i, 10 + i, -i, 0, 0.0, status))
    time.sleep(0.05)
    states = inbox.exchange([MAV.MAVLink_furuta_command_message(7, 1.5, 1)], 1.0)
    assert [m.seq for m in states] == [0, 1, 2]  # oldest first, none dropped
    assert [m.theta_counts for m in states] == [10, 11, 12]
    assert inbox.queue == [] and inbox.behind and inbox.behind_states == 2
    (command,) = poll_until(device, 1)  # what the exchange sent, before it waited
    assert command.get_type() == "FURUTA_COMMAND" and command.seq == 7 and command.voltage == 1.5
    # The device's heartbeat says it caught up; then silence: no state within the timeout.
    device.send(MAV.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3))
    start = time.monotonic()
    assert inbox.exchange([], 0.2) == []
    waited = time.monotonic() - start
    assert not inbox.behind
    assert waited > 0.19, waited
    # A fault raises, with the device's code and text.
    device.send(MAV.MAVLink_furuta_fault_message(0, 3, b"encoder lost"))
    with pytest.raises(DeviceFaultError, match="device fault 3: encoder lost"):
        inbox.exchange([], 1.0)
