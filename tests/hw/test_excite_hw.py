"""`ctrlbox excite --target hw` through the emulator: the signal is what reaches the wire, and the
run ends on a zero, disabled command as every run does."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from clitools import ctrlbox_command, env_wide
from hwtools import REALTIME

from ctrlbox.controllers.excite import ExciteOptions, excitation


@REALTIME
@pytest.mark.emulator_args("--initial", "hanging")
def test_excite_on_the_rig_sends_the_signal_and_ends_on_zero_volts(emulator):
    args = ["--signal", "prbs", "--amplitude", "0.5", "-o", "prbs_bits=5", "--duration", "1"]
    p = subprocess.run(
        ctrlbox_command(
            "excite", *args, "--target", "hw", "--port", str(emulator.link_path), "--json"
        ),
        capture_output=True,
        text=True,
        timeout=90,
        env=env_wide(),
    )
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["controller"] == "excite" and summary["steps"] == [250]
    commands = [e for e in emulator.events() if e[1] == "command"]
    volts = np.array([e[3] for e in commands])
    signal = excitation(ExciteOptions(signal="prbs", amplitude=0.5, prbs_bits=5), 0.004)
    # The device applied the first commands as sent: the PRBS's levels, in its order (the arm
    # stays inside the soft limit at 0.5 V for a second, so nothing is overridden).
    np.testing.assert_allclose(volts[:100], np.resize(signal, 100), atol=1e-6)
    last = [e for e in emulator.events() if e[1] in ("command", "disable")][-1]
    assert last[3] == 0.0 and last[4] == 0
