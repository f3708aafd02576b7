"""Plugin registry: controllers and targets found through entry points.

The core never imports ``ctrlbox.hw`` or ``ctrlbox.learned``: those (and any third-party package)
register under the entry-point groups ``ctrlbox.controllers`` and ``ctrlbox.targets`` and are
imported only when asked for by name.
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from ctrlbox.controllers.base import ControlContext, Controller, ControllerError

CONTROLLER_GROUP = "ctrlbox.controllers"
TARGET_GROUP = "ctrlbox.targets"

# The core's own entries, so that a source checkout works before `pip install -e .`.
_BUILTIN = {
    CONTROLLER_GROUP: {
        "pd": "ctrlbox.controllers.pd:PDController",
        "lqr": "ctrlbox.controllers.lqr:LQRController",
        "energy": "ctrlbox.controllers.energy:EnergySwingUp",
        "pendulum-energy": "ctrlbox.controllers.pendulum:PendulumEnergy",
        "invpend-lqr": "ctrlbox.controllers.invpend:InvPendLQR",
        "random": "ctrlbox.controllers.random_policy:RandomController",
    },
    TARGET_GROUP: {
        "sim": "ctrlbox.targets.sim:SimTarget",
        "gymnasium": "ctrlbox.targets.gym:GymTarget",
    },
}


@cache
def registered(group: str) -> dict[str, EntryPoint]:
    """Every entry of ``group`` by name: the core's built-in ones, then the installed ones."""
    found = {
        name: EntryPoint(name, value, group) for name, value in _BUILTIN.get(group, {}).items()
    }
    for ep in entry_points(group=group):
        found[ep.name] = ep
    return dict(sorted(found.items()))


def available_controllers() -> list[str]:
    """Names of every registered controller."""
    return list(registered(CONTROLLER_GROUP))


def available_targets() -> list[str]:
    """Names of every registered target."""
    return list(registered(TARGET_GROUP))


def controller_class(name: str) -> Any:
    """The class (or factory) registered as controller ``name``."""
    entries = registered(CONTROLLER_GROUP)
    if name not in entries:
        raise ControllerError(
            f"unknown controller {name!r}; valid controllers: {', '.join(entries)}"
        )
    return entries[name].load()


def make_controller(name: str, ctx: ControlContext, **options: Any) -> Controller:
    """Build controller ``name`` for ``ctx`` with its options.

    ``"A+B"`` builds the handover supervisor of swing-up ``A`` and stabilizer ``B`` (options then
    go to the supervisor: handover_angle, hysteresis, max_rate).
    """
    if "+" in name:
        import ctrlbox.values as values
        from ctrlbox.controllers.handover import HandoverOptions, HandoverSupervisor

        swing, _, stab = name.partition("+")
        return HandoverSupervisor(
            make_controller(swing, ctx),
            make_controller(stab, ctx),
            values.parse(HandoverOptions, options, name, error=ControllerError),
        )
    return controller_class(name)(ctx, **options)


def target_class(name: str) -> Any:
    """The class registered as target ``name``."""
    entries = registered(TARGET_GROUP)
    if name not in entries:
        raise ValueError(f"unknown target {name!r}; valid targets: {', '.join(entries)}")
    cls = entries[name].load()
    missing = [m for m in ("reset", "read", "step", "stop", "close") if not hasattr(cls, m)]
    if missing:  # e.g. a plugin written for the protocol before Target.step (read/state/write)
        raise ValueError(
            f"target {name!r} ({entries[name].value}) lacks {', '.join(missing)} of "
            "ctrlbox.targets.Target: a step(u) returns ctrlbox.targets.Step(applied, state, "
            "estimate) (README, 'Adding a rig')"
        )
    return cls
