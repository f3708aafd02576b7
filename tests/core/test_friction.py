"""Coulomb friction on both joints (FurutaParams.Cr, Cp): off by default, a smooth law in the
CasADi model, MuJoCo's dry friction (``frictionloss``) in the twin.

References: the mechanical power balance (what the friction takes out of the energy is
``C tanh(ω / w) ω`` on each joint), and the MuJoCo twin, whose dry friction is its own code: while
a joint slides both laws are ±C, so the trajectories agree to rounding; where a joint reverses,
MuJoCo's constraint sticks and the smooth law does not, and they differ by a bounded share of
what the friction does.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ctrlbox import FurutaModel, FurutaParams
from ctrlbox.model.furuta import furuta_energy, furuta_xdot
from ctrlbox.model.mujoco_twin import MujocoFuruta

DT, SUBSTEPS = 0.004, 8  # both engines RK4 at 0.5 ms, as in test_mujoco_crosscheck.py


def test_without_friction_the_equations_have_no_friction_terms():
    """Off by default, and off means absent: the expression every number of the project was
    computed from has no tanh, so nothing computed without friction moved."""
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u")
    assert FurutaParams().Cr == FurutaParams().Cp == 0.0
    assert "tanh" not in str(furuta_xdot(FurutaParams(), x, u))
    assert str(furuta_xdot(FurutaParams(Cr=1e-3), x, u)).count("tanh") == 1
    assert str(furuta_xdot(FurutaParams(Cr=1e-3, Cp=1e-4), x, u)).count("tanh") == 2


@pytest.mark.parametrize("Cr, Cp", [(2e-3, 0.0), (0.0, 1e-4), (2e-3, 1e-4)])
def test_the_energy_falls_by_exactly_the_power_the_friction_and_damping_take(Cr, Cp):
    """dE/dt along the model's motion = motor power − viscous losses − Coulomb losses, at random
    states: the friction torque enters the equations where the power balance says it must."""
    p = FurutaParams(Cr=Cr, Cp=Cp, coulomb_speed=0.05)
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u")
    e_dot = ca.Function("e_dot", [x, u], [ca.jtimes(furuta_energy(p, x), x, furuta_xdot(p, x, u))])
    rng = np.random.default_rng(0)
    for _ in range(200):
        xi = rng.uniform([-3, -4, -20, -30], [3, 4, 20, 30])
        xi[2:] *= rng.choice([1.0, 1e-3])  # rates inside the smooth law's width as well
        ui = rng.uniform(-5, 5)
        th_dot, al_dot = xi[2], xi[3]
        tau = p.km * (ui - p.km * th_dot) / p.Rm
        power = (
            tau * th_dot
            - p.Dr * th_dot**2
            - p.Dp * al_dot**2
            - Cr * np.tanh(th_dot / p.coulomb_speed) * th_dot
            - Cp * np.tanh(al_dot / p.coulomb_speed) * al_dot
        )
        got = float(e_dot(xi, ui))
        assert got == pytest.approx(power, rel=1e-9, abs=1e-15), (xi, ui)


def test_the_twin_agrees_to_rounding_while_the_arm_slides():
    """The arm spun at 8 rad/s with the motor off slows under Cr = 2 mN·m (from 8 to 2.4 rad/s in
    0.4 s, never near rest): both engines apply −Cr, and agree as they do without friction."""
    p = FurutaParams(Cr=2e-3)
    x0, u = np.array([0.0, 0.3, 8.0, 3.0]), np.zeros(100)
    twin = MujocoFuruta(p, timestep=DT / SUBSTEPS).rollout(x0, u, DT)
    model = FurutaModel(p, integrator="rk4", substeps=SUBSTEPS).rollout(x0, u, DT)[0]
    free = FurutaModel(integrator="rk4", substeps=SUBSTEPS).rollout(x0, u, DT)[0]
    assert np.abs(model[:, 2]).min() > 2.0  # sliding throughout
    assert np.abs(free - model)[:, :2].max() > 0.1  # the friction does something
    err = np.abs(twin - model).max(axis=0)
    assert err[:2].max() < 1e-9 and err[2:].max() < 1e-8, err


def test_the_twin_differs_only_where_the_pendulum_reverses_and_within_a_tenth():
    """A pendulum let go at 1.2 rad under Cp = 0.2 mN·m reverses four times in 1 s: there MuJoCo's
    dry friction sticks and the smooth law slips; the engines differ, by less than a tenth of
    what the friction changes (measured: 0.012 rad against 0.21 rad)."""
    p = FurutaParams(Cp=2e-4)
    x0, u = np.array([0.0, 1.2, 0.0, 0.0]), np.zeros(250)
    twin = MujocoFuruta(p, timestep=DT / SUBSTEPS).rollout(x0, u, DT)
    model = FurutaModel(p, integrator="rk4", substeps=SUBSTEPS).rollout(x0, u, DT)[0]
    free = FurutaModel(integrator="rk4", substeps=SUBSTEPS).rollout(x0, u, DT)[0]
    effect = np.abs(free - model)[:, 1].max()
    assert effect > 0.1
    assert np.abs(twin - model)[:, 1].max() < 0.1 * effect


def test_a_parameter_file_with_friction_reads_back_and_bad_values_name_the_line(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("Cr = 0.002\nCp = 1e-4\ncoulomb_speed = 0.02\n")
    p = FurutaParams.preset(rig)
    assert (p.Cr, p.Cp, p.coulomb_speed) == (0.002, 1e-4, 0.02)
    again = tmp_path / "again.toml"
    again.write_text(p.to_toml())
    assert FurutaParams.preset(again) == p
    rig.write_text("Mp = 0.03\nCr = -0.001\n")
    with pytest.raises(ValueError, match=r"rig.toml:2: Cr must be in \[0, 1\], got -0.001"):
        FurutaParams.preset(rig)
    rig.write_text("coulomb_speed = 0\n")
    with pytest.raises(ValueError, match=r"rig.toml:1: coulomb_speed"):
        FurutaParams.preset(rig)


def test_a_design_linearizes_without_the_dry_friction_and_then_holds_the_rig():
    """The smooth law's slope at rest (C / coulomb_speed) is no damping the rig has: the
    linearization a design uses leaves it out (the frictionless one, exactly), the full Jacobian
    is there on request, and the LQR designed the default way holds a rig with friction."""
    from ctrlbox.controllers.base import ControlContext
    from ctrlbox.loop import simulate
    from ctrlbox.registry import make_controller
    from ctrlbox.tasks import get_task

    p = FurutaParams(Cr=2e-3, Cp=1e-4)
    model, free = FurutaModel(p), FurutaModel()
    A, B = model.linearize(model.upright)
    A0, B0 = free.linearize(free.upright)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(B, B0)
    A_dry, _ = model.linearize(model.upright, dry_friction=True)
    extra = A_dry - A0  # the slope of C tanh(ω / w) at ω = 0, through the inverse mass matrix
    assert np.abs(extra[2:, 2:]).max() > 100 * np.abs(A0[2:, 2:]).max()
    task = get_task("stabilize")
    lqr = make_controller("lqr", ControlContext(model=model, dt=task.dt, task=task.name))
    result = simulate(lqr, task, 3, seed=0, batch_size=3, model=model)
    assert all(ep.steps == task.horizon for ep in result.episodes)
    assert min(float(ep.rewards.sum()) for ep in result.episodes) > 5.8
