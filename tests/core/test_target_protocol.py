"""A target registered under ``ctrlbox.targets`` must have the Target protocol's calls: one that
lacks ``step`` (a plugin written for the older read/state/write protocol) is refused with one
line that names what is missing and where the protocol is described."""

from __future__ import annotations

from importlib.metadata import EntryPoint

import pytest

from ctrlbox import registry
from ctrlbox.targets.base import Step, Target


class OldTarget:  # the protocol before Target.step
    name, dt, paced = "old", 0.004, False

    def reset(self, x0): ...
    def read(self): ...
    def state(self): ...
    def write(self, u): ...
    def stop(self): ...
    def close(self): ...


def test_a_registered_target_without_step_is_refused_in_one_line(monkeypatch):
    entries = dict(registry.registered(registry.TARGET_GROUP))
    entries["old"] = EntryPoint("old", f"{__name__}:OldTarget", registry.TARGET_GROUP)
    monkeypatch.setattr(registry, "registered", lambda group: entries)
    with pytest.raises(ValueError) as info:
        registry.target_class("old")
    message = str(info.value)
    assert "\n" not in message
    assert "lacks step of ctrlbox.targets.Target" in message and "Adding a rig" in message
    # The built-in targets have every call, and the protocol says so at run time too.
    for name in ("sim", "gymnasium"):
        cls = registry.target_class(name)
        assert all(callable(getattr(cls, m)) for m in ("reset", "read", "step", "stop", "close"))
    assert not isinstance(OldTarget(), Target)
    assert Step._fields == ("applied", "state", "estimate")
