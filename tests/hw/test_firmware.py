"""The reference firmware (hw/firmware) against the host: its ELF in simavr on the simulated
bench (`ctrlbox emulate --mcu`), over the bench's pseudo-terminal, and its protocol code built
for this machine. Skipped, with the reason, where avr-gcc or libsimavr cannot be had."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from clitools import ctrlbox_command, env_wide
from hwtools import EMULATOR_STALE, MAV, REALTIME, Rig, encode, firmware_tools_missing

from ctrlbox.hw.commands import FIRMWARE_DIR, build_firmware
from ctrlbox.hw.link import FrameParser, Link, LinkStats

PROTOCOL_MD = FIRMWARE_DIR.parent / "PROTOCOL.md"
LQR_TOLERANCE = 0.05  # return difference, MCU bench vs Python emulator, same run
SWINGUP_TOLERANCE = 0.1  # the handover may land a tick apart, which moves the return more
TICK_BUDGET = 0.25  # the worst tick handler time, as a fraction of the 4 ms period
BAUD = "1000000"  # the firmware's (exact at 16 MHz); a pseudo-terminal ignores it


@pytest.fixture(scope="session")
def firmware_built() -> None:
    """Build the firmware and the bench once (default settings and the 50 ms watchdog)."""
    missing = firmware_tools_missing()
    if missing:
        pytest.skip(f"firmware tools not available ({missing}): make -C hw/firmware deps")
    for board, watchdog in (("rig", "250"), ("rig", "50"), ("qube", "250")):
        settings = {"RATE_HZ": "250", "WATCHDOG_MS": watchdog, "VOLTAGE_LIMIT": "5.0"}
        build_firmware({**settings, "BOARD": board})


def mcu_rig(tmp_path: Path, *args: str) -> Rig:
    return Rig(tmp_path, "--mcu", "--mcu-stats", str(tmp_path / "stats.json"), *args)


def bench_stats(tmp_path: Path) -> dict:
    return json.loads((tmp_path / "stats.json").read_text())


def run_cli(*args: str, timeout: float = 90) -> tuple[subprocess.CompletedProcess, dict | None]:
    p = subprocess.run(
        ctrlbox_command("run", *args, "--json"),
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env_wide(),
    )
    lines = p.stdout.strip().splitlines()
    return p, (json.loads(lines[-1]) if lines and lines[-1].startswith("{") else None)


def hw_args(rig: Rig, *extra: str) -> list[str]:
    return ["--target", "hw", "--port", str(rig.link_path), "--baud", BAUD,
            "--target-option", "tlog=none", *extra]  # fmt: skip


def through(tmp_path: Path, rig_args: tuple[str, ...], run_args: tuple[str, ...], mcu: bool):
    """One `ctrlbox run` through the MCU bench or the Python emulator; (process, summary).

    Both with the host's stale limit of ``EMULATOR_STALE`` (conftest): the Python emulator, the
    reference here, stalls now and then on a loaded machine. The MCU's own timing is checked at
    the default limit below.
    """
    folder = tmp_path / ("mcu" if mcu else "emulator")
    folder.mkdir()
    rig = mcu_rig(folder, *rig_args) if mcu else Rig(folder, *rig_args)
    try:
        return run_cli(*run_args, *hw_args(rig), *EMULATOR_STALE)
    finally:
        rig.stop()


# ---------------------------------------------------------------------------- protocol code
def worked_examples() -> list[bytes]:
    """The frames of PROTOCOL.md's "Worked examples", in order."""
    section = PROTOCOL_MD.read_text().split("## Worked examples", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```text\n(.*?)\n```", section, re.S)
    return [bytes.fromhex(block) for block in blocks]


@pytest.mark.usefixtures("firmware_built")
def test_protocol_md_worked_examples_decode_the_same_in_the_firmware_code():
    unit = subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), "unit"], capture_output=True,
                          text=True)  # fmt: skip
    assert unit.returncode == 0, unit.stdout + unit.stderr  # the device rules (selftest)
    assert "all checks passed" in unit.stdout
    test = str(FIRMWARE_DIR / "build" / "protocol_test")
    frames = worked_examples()
    assert len(frames) == 2
    stream = b"".join(frames)
    decoded = subprocess.run([test, "decode", *(f"{b:02X}" for b in stream)],
                             capture_output=True, text=True, check=True)  # fmt: skip
    firmware = [json.loads(line) for line in decoded.stdout.splitlines()]
    host = [(m.seq, m.voltage, m.enable) for m in FrameParser(LinkStats()).feed(stream)]
    assert [(c["seq"], c["voltage"], c["enable"]) for c in firmware] == host
    assert host == [(1, 1.5, 1), (2, 0.0, 0)]  # what PROTOCOL.md's tables say
    # The firmware's library packs the same bytes (trailing zeros trimmed in the second).
    for (seq, volts, enable, packet_seq), frame in zip(
        [(1, 1.5, 1, 0), (2, 0, 0, 1)], frames, strict=True
    ):
        out = subprocess.run([test, "encode", str(seq), str(volts), str(enable), str(packet_seq)],
                             capture_output=True, text=True, check=True)  # fmt: skip
        assert bytes.fromhex(out.stdout) == frame


# ---------------------------------------------------------------------------- closed loop
@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_lqr_through_the_mcu_returns_what_it_returns_through_the_emulator(tmp_path):
    run = ("-c", "lqr", "--task", "stabilize", "--target-option", "zero=device")
    results = {}
    for mcu in (True, False):
        p, s = through(tmp_path, ("--initial", "upright"), run, mcu)
        assert p.returncode == 0, p.stderr
        assert s["steps"] == [1500] and not any(s["terminated"])
        assert s["target_stats"]["missed_states"] == 0
        results[mcu] = s["returns"][0]
    assert results[True] == pytest.approx(results[False], abs=LQR_TOLERANCE)
    assert results[True] > 0.99 * 6.0  # held upright the whole 6 s


@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_energy_swingup_through_the_mcu_returns_what_it_returns_through_the_emulator(tmp_path):
    run = ("-c", "energy", "--handover", "lqr", "--task", "swingup")
    results = {}
    for mcu in (True, False):
        p, s = through(tmp_path, (), run, mcu)
        assert p.returncode == 0, p.stderr
        assert not any(s["terminated"]) and len(s["switch_steps"][0]) == 1  # swung up, caught
        results[mcu] = s["returns"][0]
    assert results[True] == pytest.approx(results[False], abs=SWINGUP_TOLERANCE)


@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_lqr_through_the_qube_profile_returns_what_it_returns_through_the_emulator(tmp_path):
    """BOARD=qube: the firmware reads the (simulated) Qube-Servo 2 over SPI each tick."""
    run = ("-c", "lqr", "--task", "stabilize", "--target-option", "zero=device")
    p, s = through(tmp_path, ("--mcu-board", "qube", "--initial", "upright"), run, True)
    assert p.returncode == 0, p.stderr
    assert s["steps"] == [1500] and not any(s["terminated"])
    assert s["target_stats"]["missed_states"] == 0
    stats = bench_stats(tmp_path / "mcu")
    assert stats["board"] == "qube" and stats["qube_bad_frames"] == 0
    # One SPI frame per tick. The frame ends (hal_motor) a little before device_tick counts the
    # tick, after it has packed the state: a snapshot taken in between sees one frame more.
    ticks = stats["firmware"]["ticks"]
    assert ticks > 1500 and stats["qube_frames"] - ticks in (0, 1)
    p, emulated = through(tmp_path, ("--initial", "upright"), run, False)
    assert p.returncode == 0, p.stderr
    assert s["returns"][0] == pytest.approx(emulated["returns"][0], abs=LQR_TOLERANCE)


def assert_rate_held(s: dict, stats: dict, steps: int) -> None:
    """The host got every state on the 250 Hz grid; the MCU kept up with every tick."""
    assert s["steps"] == [steps] and not any(s["terminated"])
    target = s["target_stats"]
    assert target["missed_states"] == 0 and target["seq_gaps"] == 0  # contiguous seq numbers
    assert s["deadline_misses"] <= steps // 1000  # 0.1 %
    fw = stats["firmware"]
    assert fw["tick_overruns"] == 0 and fw["tx_dropped"] == 0 and fw["rx_overflow"] == 0
    assert fw["encoder_errors"] == 0
    # Tick interval on the MCU's clock: the busy pin rises within a few us of the 4 ms grid.
    assert 3990 <= stats["tick_interval_min_us"] <= stats["tick_interval_max_us"] <= 4010
    assert stats["tick_max_cycles"] < TICK_BUDGET * stats["period_cycles"]
    # The simulation kept pace with the wall clock: no lag of over 5 periods (20 ms).
    assert stats["realtime_lag_max_us"] < 20_000


@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_twenty_seconds_at_250_hz_with_contiguous_states_and_a_short_tick(tmp_path):
    rig = mcu_rig(tmp_path, "--initial", "upright")
    try:
        p, s = run_cli("-c", "lqr", "--task", "stabilize", "--target-option", "zero=device",
                       "--duration", "20", *hw_args(rig))  # fmt: skip
    finally:
        rig.finish()
    assert p.returncode == 0, p.stderr
    assert_rate_held(s, bench_stats(tmp_path), 5000)


# ---------------------------------------------------------------------------- safety
@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_sigkill_of_the_host_trips_the_mcu_watchdog_within_its_period(tmp_path):
    rig = mcu_rig(tmp_path, "--initial", "upright", "--watchdog-ms", "50")
    try:
        host = subprocess.Popen(
            ctrlbox_command("run", "-c", "lqr", "--task", "stabilize", "--duration", "30",
                            "--target-option", "zero=device", *hw_args(rig)),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_wide(),
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while sum(e[1] == "rx" for e in rig.events()) < 100:
            assert time.monotonic() < deadline and host.poll() is None, "the host never commanded"
            time.sleep(0.05)
        host.kill()
        host.communicate()
        time.sleep(0.5)
    finally:
        rig.finish()
    events = rig.events()
    last = [e for e in events if e[1] == "rx"][-1]
    assert last[4] == 1  # SIGKILL: no disable was sent, the last command still drives
    after = [e for e in events if e[1] == "output" and e[0] > last[0]]
    off = next(e for e in after if e[3] == 0.0 and e[4] == 0)
    # Zero once no command came for 50 ms: at the first tick after that (4 ms grid), plus the
    # last frame's bytes on the MCU's UART and the bench's 50 us sampling of the pins.
    assert 0.050 <= off[0] - last[0] <= 0.050 + 0.004 + 0.001
    assert all(e[3] != 0.0 for e in after if e[0] < off[0])  # nothing zeroed it earlier
    stats = bench_stats(tmp_path)["firmware"]
    assert stats["watchdog_trips"] == 1


def handshake(link: Link) -> None:
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        link.send(MAV.MAVLink_heartbeat_message(0, 8, 0, 0, 4, 3))
        if any(m.get_type() == "FURUTA_CONFIG" for m in link.poll(0.2)):
            return
    raise AssertionError("no FURUTA_CONFIG from the MCU")


def unknown_frame(seq: int) -> bytes:
    """A well-formed MAVLink 2 frame of a message id this dialect does not have."""
    from pymavlink.mavutil import x25crc

    frame = bytearray(encode([MAV.MAVLink_furuta_command_message(seq, 3.0, 1)], 255)[0])
    frame[7:10] = (42099).to_bytes(3, "little")
    crc = x25crc(bytes(frame[1:-2]))
    crc.accumulate(bytes([0]))  # a CRC extra of 0, as a sender of another dialect might use
    frame[-2:] = crc.crc.to_bytes(2, "little")
    return bytes(frame)


@REALTIME
@pytest.mark.usefixtures("firmware_built")
def test_bad_frames_are_ignored_and_counted_and_disable_zeros_at_the_next_tick(tmp_path):
    rig = mcu_rig(tmp_path, "--initial", "upright")
    link = Link.open(str(rig.link_path), int(BAUD))
    seq, states, faults, gaps = 0, [], [], []

    def answer(n: int, voltage: float, enable: int = 1, inject: bytes = b"") -> None:
        """Answer the next n states (the newest of those that arrived together, as HwTarget)."""
        nonlocal seq
        got = 0
        while got < n:
            fresh = 0
            for m in link.poll(0.1):
                if m.get_type() == "FURUTA_FAULT":
                    faults.append(m.code)
                if m.get_type() != "FURUTA_STATE":
                    continue
                if states:
                    gaps.append(m.seq - states[-1].seq - 1)
                states.append(m)
                fresh += 1
            if not fresh:
                continue
            got += fresh
            if inject:
                link.stream.write(inject)
                inject = b""
            seq += 1
            link.send(MAV.MAVLink_furuta_command_message(seq, voltage, enable))

    try:
        handshake(link)
        answer(50, 0.5)
        corrupt = bytearray(
            encode([MAV.MAVLink_furuta_command_message(seq + 1000, 3.0, 1)], 255)[0]
        )
        corrupt[12] ^= 0x40  # a payload byte: LEN intact, the checksum fails
        answer(20, 0.5, inject=bytes(corrupt) + unknown_frame(seq + 2000))
        answer(5, math.nan)  # a command that is not finite: a fault, the motor off
        answer(5, 0.5)
        answer(1, 0.0, enable=0)  # the disable, sent as a host exits
        disable_seq = seq
        answer(10, 0.0, enable=0)
    finally:
        link.close()
        rig.finish()
    fw = bench_stats(tmp_path)["firmware"]
    assert fw["rx_bad_crc"] == 1 and fw["rx_unknown"] == 1, str(fw)
    assert fw["rx_parse_errors"] == 0 and fw["rx_overflow"] == 0, str(fw)
    assert fw["bad_commands"] >= 1 and faults.count(4) >= 1  # FURUTA_FAULT_BAD_COMMAND
    assert set(gaps) == {0}  # every state arrived, in order
    events = rig.events()
    outputs = [e for e in events if e[1] == "output"]
    assert {round(e[3], 3) for e in outputs} <= {0.0, 0.495}  # 0.5 V in 12 V / 800 counts
    assert [e[2] for e in events if e[1] == "rx"].count(disable_seq) == 1
    t_disable = next(e[0] for e in events if e[1] == "rx" and e[2] == disable_seq)
    t_off = next(e[0] for e in outputs if e[0] > t_disable)
    assert next(e for e in outputs if e[0] > t_disable)[3:] == (0.0, 0)
    assert t_off - t_disable <= 0.004 + 0.0005  # at the next tick
    after = [s for s in states if s.command_seq >= disable_seq]
    assert after and all(s.status & MAV.FURUTA_STATUS_MOTOR_ENABLED == 0 for s in after)
    assert all(s.voltage == 0.0 for s in after)


@pytest.mark.slow
@pytest.mark.usefixtures("firmware_built")
def test_a_minute_of_lqr_at_250_hz_on_the_mcu(tmp_path):
    rig = mcu_rig(tmp_path, "--initial", "upright")
    try:
        p, s = run_cli("-c", "lqr", "--task", "stabilize", "--target-option", "zero=device",
                       "--duration", "60", *hw_args(rig), timeout=150)  # fmt: skip
    finally:
        rig.finish(signal.SIGTERM)
    assert p.returncode == 0, p.stderr
    assert_rate_held(s, bench_stats(tmp_path), 15000)
    assert s["return_mean"] > 0.99 * 60.0
