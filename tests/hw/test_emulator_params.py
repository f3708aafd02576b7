"""`emulate --params FILE`: the emulated rig is the rig of a parameter file."""

from __future__ import annotations

from ctrlbox.hw.emulator import Emulator
from ctrlbox.hw.emulator_config import EmulatorConfig
from ctrlbox.model.params import FurutaParams


def test_the_emulator_simulates_the_rig_of_a_parameter_file(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("Mp = 0.05\nLp = 0.2\n")
    emulator = Emulator(EmulatorConfig(params=str(path)), link_path=tmp_path / "rig")
    try:
        emulator.start()
        params = emulator.model.params
        expected = FurutaParams.preset(str(path))
        assert (params.Mp, params.Lp, params.Jp) == (expected.Mp, expected.Lp, expected.Jp)
    finally:
        emulator.close()
