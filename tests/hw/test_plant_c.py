"""The simulated bench's plant (hw/firmware/sim/plant.c, what `emulate --mcu` runs the firmware
against) against the CasADi model: the same equations in a second language, friction included.
plant.c is built for this machine as a shared library and called through ctypes."""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from ctrlbox import FurutaModel, FurutaParams
from ctrlbox.hw.commands import FIRMWARE_DIR, PLANT_FIELDS

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc)")


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    lib = tmp_path_factory.mktemp("plant") / "plant.so"
    sim = FIRMWARE_DIR / "sim"
    subprocess.run(
        ["cc", "-O2", "-shared", "-fPIC", "-o", str(lib), str(sim / "plant.c"), "-lm"], check=True
    )
    so = ctypes.CDLL(str(lib))
    so.plant_xdot.restype = None
    return so


class Params(ctypes.Structure):
    # plant_params_t, field for field: the order of PLANT_FIELDS is the struct's
    _fields_ = [(name, ctypes.c_double) for name in PLANT_FIELDS]


def c_xdot(so, p: FurutaParams, x: np.ndarray, u: float) -> np.ndarray:
    params = Params(*(float(getattr(p, n)) for n in PLANT_FIELDS))
    xs = (ctypes.c_double * 4)(*x)
    dx = (ctypes.c_double * 4)()
    so.plant_xdot(ctypes.byref(params), xs, ctypes.c_double(u), dx)
    return np.array(dx[:])


@pytest.mark.parametrize(
    "params",
    [
        FurutaParams(),
        FurutaParams.preset("quanser"),
        FurutaParams(Cr=2e-3, Cp=1e-4, coulomb_speed=0.05),
        FurutaParams(Mp=0.03, Lp=0.15, Cr=5e-4),
    ],
    ids=["paper", "quanser", "friction", "other-rig-with-arm-friction"],
)
def test_the_benchs_plant_is_the_casadi_model(plant, params):
    model = FurutaModel(params)
    rng = np.random.default_rng(1)
    for _ in range(300):
        x = rng.uniform([-3, -4, -20, -30], [3, 4, 20, 30])
        x[2:] *= rng.choice([1.0, 1e-3])  # inside the smooth law's width too
        u = float(rng.uniform(-5, 5))
        want = np.asarray(model.xdot(x, u), dtype=float).reshape(-1)
        np.testing.assert_allclose(c_xdot(plant, params, x, u), want, rtol=1e-12, atol=1e-12)


def test_a_friction_the_c_plant_lacks_would_be_seen(plant):
    """The check can fail: the CasADi model with arm friction against a C plant told none."""
    with_friction = FurutaModel(FurutaParams(Cr=2e-3))
    x = np.array([0.1, 0.5, 3.0, -1.0])
    got = c_xdot(plant, FurutaParams(), x, 1.0)
    assert abs(got[2] - float(np.asarray(with_friction.xdot(x, 1.0)).reshape(-1)[2])) > 1.0
