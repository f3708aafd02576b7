"""`ctrlbox identify` on the `.tlog` of `--target hw`: an emulated rig with a weaker motor
(`ctrlbox emulate --params`) excited through the hardware path, its parameters recovered from
the encoder counts the device sent; and logs identify cannot use, refused in one line."""

from __future__ import annotations

import json
import struct
import subprocess

import pytest
from clitools import ctrlbox, ctrlbox_command, env_wide, one_line_error
from hwtools import REALTIME, Rig

from ctrlbox.model import FurutaParams

WEAK_MOTOR = "km = 0.030\nDr = 0.0006\n"


@pytest.fixture(scope="module")
def excited(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tlog-identify")
    truth = folder / "weak.toml"
    truth.write_text(WEAK_MOTOR)
    rig = Rig(folder, "--params", str(truth))
    tlog = folder / "excite.tlog"
    try:
        p = subprocess.run(
            ctrlbox_command(
                "excite",
                "--signal",
                "prbs",
                "--amplitude",
                "1.5",
                "--duration",
                "10",
                "--target",
                "hw",
                "--port",
                str(rig.link_path),
                "--tlog",
                str(tlog),
            ),
            capture_output=True,
            text=True,
            timeout=120,
            env=env_wide(),
        )
    finally:
        rig.stop()
    assert p.returncode == 0, p.stderr
    return folder, tlog, FurutaParams.preset(str(truth))


@REALTIME
def test_identify_recovers_the_emulated_rigs_motor_from_its_tlog(excited):
    folder, tlog, truth = excited
    out = folder / "rig.toml"
    p = ctrlbox("identify", str(tlog), "--out", str(out), "--json", timeout=600)
    assert p.returncode == 0, p.stderr
    result = json.loads(p.stdout.splitlines()[-1])
    estimates = result["estimates"]
    for name in ("km", "Dr", "Lp", "Lr"):
        e, true = estimates[name], getattr(truth, name)
        assert abs(e["value"] - true) < 0.05 * true, (name, e, true)
        assert abs(e["value"] - true) < 5 * e["std"], (name, e, true)
    # the weaker motor is seen as one: km well below the preset's 0.042
    assert estimates["km"]["interval_95"][1] < 0.036
    # the emulator quantizes to whole counts and adds no noise: the residuals are quantization's
    step = 2 * 3.141592653589793 / 2048
    assert result["sigma_rad"] < step / 12**0.5 * 1.2
    assert FurutaParams.preset(str(out)).km == pytest.approx(estimates["km"]["value"])


def _record(t_us: int, frame: bytes) -> bytes:
    return struct.pack(">Q", t_us) + frame


def test_a_log_of_another_dialect_and_a_truncated_log_are_refused(excited, tmp_path):
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    frames = [
        common.MAVLink_attitude_message(4 * k, 0.0, 0.1, 0.2, 0.0, 0.0, 0.0).pack(mav)
        for k in range(50)
    ]
    other = tmp_path / "autopilot.tlog"
    other.write_bytes(
        b"".join(_record(1_700_000_000_000_000 + 4000 * k, f) for k, f in enumerate(frames))
    )
    out = tmp_path / "rig.toml"
    p = ctrlbox("identify", str(other), "--out", str(out))
    assert p.returncode == 2
    line = one_line_error(p)
    assert "autopilot.tlog" in line
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(excited[1].read_bytes()[:6000])  # a few dozen samples, the last one cut
    p = ctrlbox("identify", str(cut), "--out", str(out))
    assert p.returncode == 2
    assert "too short to identify" in one_line_error(p)
    assert not out.exists() and not (tmp_path / "rig-fit.png").exists()
