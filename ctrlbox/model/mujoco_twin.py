"""A MuJoCo twin of the Furuta pendulum, to cross-check the CasADi model with a second engine.

This module is for verification, not for the hot path: :class:`MujocoFuruta` simulates the same rig
as :class:`ctrlbox.FurutaModel`, from the MJCF file ``ctrlbox/model/furuta.xml``, so that the
hand-derived CasADi equations of motion (docs/architecture.md, "Plant") can be compared with what a
general-purpose multibody engine computes from the rig's geometry and masses. It also gives users a
second physics engine (and a 3D scene) for the same plant. It is imported explicitly
(``from ctrlbox.model.mujoco_twin import MujocoFuruta``); ``ctrlbox`` itself never imports
``mujoco``.

Modelling choices (documented in the XML as well):

- Geometry and conventions are ctrlbox's: the arm turns about world +z (``theta``) and pivots at
  its centre on the motor axis; the pendulum hangs from the arm tip at distance ``Lr`` on a hinge
  along the arm (``alpha``, 0 hanging down, gravity along -z). The hinge axes are chosen so that the
  coupling term of the mass matrix is ``+c2 cos(alpha)``, with the CasADi model's signs.
- The CasADi mass matrix ``[[c0 + c1 sin²α, c2 cos α], [c2 cos α, c3]]`` carries the pendulum's own
  inertia ``Jp`` only about the pendulum axis (a physical thin rod would add ``Jp sin²α`` about the
  vertical axis) and the arm's inertia ``Jr`` about the motor axis. MuJoCo's compiler rejects body
  inertias that violate the triangle inequality, so both bodies are point masses at their centres of
  mass (a tiny isotropic inertia ``EPS``, which MuJoCo needs) and ``Jr``, ``Jp`` are joint
  armature, which adds exactly to the diagonal of the mass matrix. The armatures are reduced by the
  ``EPS`` contributions, so the mass matrix is the CasADi one to rounding.
- Motor: ``tau = km (u - km theta_dot) / Rm``. A ``motor`` actuator with gear ``km/Rm`` and
  ``ctrlrange = ±voltage_limit`` takes the voltage; the back-EMF ``km²/Rm`` is added to the arm
  joint's viscous damping (``Dr + km²/Rm``); the pendulum joint has damping ``Dp``.
- Coulomb friction (``Cr``, ``Cp``; none by default) is each joint's ``frictionloss``, MuJoCo's
  dry friction, a constraint force of at most ``C``. The CasADi model's law is smooth
  (``C tanh(ω / coulomb_speed)``): the two agree while a joint slides, not where it sticks.
- Integrator: MuJoCo's classical RK4 (all forces explicit) at 0.5 ms by default, so that a
  comparison with the CasADi RK4 measures the model rather than the integrator.

The XML holds the default (paper) values of :class:`~ctrlbox.FurutaParams`; other parameters are
written into the same named elements through :class:`mujoco.MjSpec` before compiling, so the XML
stays the single source of the model's structure.

One difference in use: :meth:`MujocoFuruta.step` clips the voltage to ``±voltage_limit`` (as the
actuator's ``ctrlrange`` does), while :meth:`ctrlbox.FurutaModel.step` applies the voltage it is
given; compare the two with voltages inside the limit.
"""

from __future__ import annotations

import math
from importlib import resources

import mujoco
import numpy as np

from ctrlbox.model.params import FurutaParams

#: Name of the packaged MJCF file (in ``ctrlbox.model``).
XML_NAME = "furuta.xml"


def load_xml() -> str:
    """Return the text of the packaged MJCF model ``ctrlbox/model/furuta.xml``."""
    return resources.files("ctrlbox.model").joinpath(XML_NAME).read_text(encoding="utf-8")


def _point_inertia(body: mujoco.MjsBody) -> float:
    """The isotropic inertia ``EPS`` of a point-like body in the XML (checked to be isotropic)."""
    inertia = np.asarray(body.inertia, dtype=float)
    if not np.all(inertia == inertia[0]):
        raise ValueError(
            f"body {body.name!r} must have an isotropic diaginertia (a point mass), got {inertia}"
        )
    return float(inertia[0])


def _set_linear_damping(joint: mujoco.MjsJoint, value: float) -> None:
    """Set a joint's viscous damping (MuJoCo >= 4 stores polynomial coefficients ``a, b, c``)."""
    if np.ndim(joint.damping):
        joint.damping = [value, 0.0, 0.0]
    else:  # older MuJoCo: a scalar
        joint.damping = value


def build_spec(params: FurutaParams | None = None) -> mujoco.MjSpec:
    """Parse the packaged MJCF and, if ``params`` is given, write its values into the model.

    Parameters
    ----------
    params : FurutaParams, optional
        Parameters to write into the named elements (bodies ``arm``/``pendulum``, joints
        ``theta``/``alpha``, actuator ``motor``, visual geoms). ``None`` keeps the XML verbatim
        (the default ``FurutaParams()`` values).

    Returns
    -------
    mujoco.MjSpec
        The (uncompiled) specification.
    """
    spec = mujoco.MjSpec.from_string(load_xml())
    if params is None:
        return spec
    p = params
    arm, pend = spec.body("arm"), spec.body("pendulum")
    theta, alpha = spec.joint("theta"), spec.joint("alpha")
    motor = spec.actuator("motor")
    eps_arm, eps_pend = _point_inertia(arm), _point_inertia(pend)

    spec.option.gravity = [0.0, 0.0, -p.g]
    arm.mass = p.Mr
    pend.pos = [p.Lr, 0.0, 0.0]
    pend.mass = p.Mp
    pend.ipos = [0.0, 0.0, -p.Lp / 2.0]
    # The isotropic point inertias add eps_arm + eps_pend about the motor axis and eps_pend about
    # the pendulum axis (the two joint axes are orthogonal): the armatures make up the rest.
    theta.armature = p.Jr - eps_arm - eps_pend
    alpha.armature = p.Jp - eps_pend
    if theta.armature < 0 or alpha.armature < 0:
        raise ValueError(
            f"Jr and Jp must exceed the XML's point inertias; got Jr={p.Jr}, Jp={p.Jp}"
        )
    _set_linear_damping(theta, p.Dr + p.km**2 / p.Rm)
    _set_linear_damping(alpha, p.Dp)
    # Coulomb friction: MuJoCo's dry friction (a soft constraint, no smoothing width), where the
    # CasADi model has its smooth tanh law; both are ±C while a joint slides.
    theta.frictionloss = p.Cr
    alpha.frictionloss = p.Cp
    gear = np.zeros(6)
    gear[0] = p.km / p.Rm
    motor.gear = gear
    motor.ctrlrange = [-p.voltage_limit, p.voltage_limit]
    spec.geom("arm_rod").fromto = [0.0, 0.0, 0.0, p.Lr, 0.0, 0.0]
    spec.geom("pendulum_rod").fromto = [0.0, 0.0, 0.0, 0.0, 0.0, -p.Lp]
    return spec


class MujocoFuruta:
    """MuJoCo simulation of the Furuta pendulum in ctrlbox's conventions, numpy in and out.

    Parameters
    ----------
    params : FurutaParams, optional
        Rig parameters; default ``FurutaParams()`` (the XML's values, used verbatim).
    timestep : float, optional
        Largest RK4 step in seconds; default the XML's (0.5 ms). :meth:`step` splits its ``dt``
        into ``ceil(dt / timestep)`` equal RK4 steps.

    Attributes
    ----------
    params : FurutaParams
    model : mujoco.MjModel
    data : mujoco.MjData
        The simulation state, ``qpos = (theta, alpha)``, ``qvel = (theta_dot, alpha_dot)``.
    timestep : float

    Examples
    --------
    >>> twin = MujocoFuruta()
    >>> x1 = twin.step(np.array([0.0, 0.1, 0.0, 0.0]), 0.0, 0.004)
    >>> x1.shape
    (4,)
    """

    def __init__(self, params: FurutaParams | None = None, timestep: float | None = None) -> None:
        self.params = params if params is not None else FurutaParams()
        spec = build_spec(None if self.params == FurutaParams() else self.params)
        if timestep is not None:
            if not timestep > 0:
                raise ValueError(f"timestep must be > 0, got {timestep}")
            spec.option.timestep = float(timestep)
        self.model: mujoco.MjModel = spec.compile()
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        self.timestep = float(self.model.opt.timestep)
        self._scratch = mujoco.MjData(self.model)
        self._u_lo, self._u_hi = (float(v) for v in self.model.actuator_ctrlrange[0])
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ state
    def set_state(self, x: np.ndarray) -> None:
        """Set the state ``x = (theta, alpha, theta_dot, alpha_dot)`` and recompute derived data.

        Parameters
        ----------
        x : array_like, shape (4,)
        """
        x = self._check_state(x)
        self.data.qpos[:] = x[:2]
        self.data.qvel[:] = x[2:]
        mujoco.mj_forward(self.model, self.data)

    def get_state(self) -> np.ndarray:
        """The current state ``(theta, alpha, theta_dot, alpha_dot)``.

        Returns
        -------
        numpy.ndarray, shape (4,)
        """
        return np.concatenate([self.data.qpos, self.data.qvel])

    # ------------------------------------------------------------------ simulation
    def step(self, x: np.ndarray, u: float, dt: float) -> np.ndarray:
        """State after ``dt`` seconds at constant voltage ``u``, as :meth:`FurutaModel.step`.

        The voltage is clipped to ``±voltage_limit`` (the actuator's ``ctrlrange``) and held
        constant over ``dt``, which is integrated in ``ceil(dt / timestep)`` equal RK4 steps. The
        simulation state (:attr:`data`) is left at the returned state.

        Parameters
        ----------
        x : array_like, shape (4,)
            State ``(theta, alpha, theta_dot, alpha_dot)``.
        u : float
            Motor voltage in V.
        dt : float
            Duration in seconds, > 0.

        Returns
        -------
        numpy.ndarray, shape (4,)
        """
        self.set_state(x)
        self._advance(u, dt)
        return self.get_state()

    def rollout(self, x0: np.ndarray, u_seq: np.ndarray, dt: float) -> np.ndarray:
        """Open-loop trajectory from ``x0`` under the voltages ``u_seq``, each held for ``dt``.

        Parameters
        ----------
        x0 : array_like, shape (4,)
            Initial state.
        u_seq : array_like, shape (T,)
            Voltages (clipped to ``±voltage_limit``).
        dt : float
            Duration of each voltage sample in seconds.

        Returns
        -------
        numpy.ndarray, shape (T + 1, 4)
            States, the first being ``x0``.
        """
        u_seq = np.asarray(u_seq, dtype=float)
        if u_seq.ndim != 1:
            raise ValueError(f"u_seq must have shape (T,), got {u_seq.shape}")
        self.set_state(x0)
        out = np.empty((u_seq.shape[0] + 1, 4))
        out[0] = self.get_state()
        for t, u in enumerate(u_seq):
            self._advance(float(u), dt)
            out[t + 1] = self.get_state()
        return out

    # ------------------------------------------------------------------ analysis
    def mass_matrix(self, alpha: float) -> np.ndarray:
        """MuJoCo's joint-space mass matrix at pendulum angle ``alpha`` (``mj_fullM``).

        Uses a scratch :class:`mujoco.MjData`; the simulation state is not touched.

        Parameters
        ----------
        alpha : float
            Pendulum angle in rad (the matrix does not depend on ``theta``).

        Returns
        -------
        numpy.ndarray, shape (2, 2)
            Rows and columns ordered ``(theta, alpha)``.
        """
        d = self._scratch
        d.qpos[:] = [0.0, float(alpha)]
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.model, d)
        M = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, d, M)
        return M

    # ------------------------------------------------------------------ internals
    def _advance(self, u: float, dt: float) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        n = max(1, math.ceil(dt / self.timestep - 1e-9))
        self.model.opt.timestep = dt / n
        self.data.ctrl[0] = min(max(float(u), self._u_lo), self._u_hi)
        mujoco.mj_step(self.model, self.data, n)

    @staticmethod
    def _check_state(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.shape != (4,):
            raise ValueError(f"x must have shape (4,), got {x.shape}")
        return x
