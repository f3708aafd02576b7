"""Tasks from other packages (entry-point group ``ctrlbox.tasks``): a registered Task, or a
callable that builds one, joins the registry; a plugin that fails, is no Task, is misnamed or
takes a built-in's name is left out with a warning, and the built-in tasks are untouched."""

from __future__ import annotations

import dataclasses
import sys
import types
from importlib.metadata import EntryPoint

import pytest

from ctrlbox.tasks import TASK_GROUP, TASKS, get_task, plugin_tasks


@pytest.fixture
def plugin_module(monkeypatch):
    module = types.ModuleType("ctrlbox_task_plugin_test")
    pendulum = get_task("pendulum")
    module.short = dataclasses.replace(pendulum, name="short-pendulum", horizon=50)
    module.make = lambda: dataclasses.replace(pendulum, name="made-pendulum")
    module.misnamed = dataclasses.replace(pendulum, name="other")
    module.clash = dataclasses.replace(pendulum, name="stabilize")
    module.not_a_task = {"name": "dict"}

    def broken():
        raise RuntimeError("its environment is not installed")

    module.broken = broken
    monkeypatch.setitem(sys.modules, module.__name__, module)
    return module.__name__


def _ep(name: str, attr: str, module: str) -> EntryPoint:
    return EntryPoint(name, f"{module}:{attr}", TASK_GROUP)


def test_a_registered_task_or_factory_joins_and_the_bad_ones_are_left_out(plugin_module):
    eps = [
        _ep("short-pendulum", "short", plugin_module),
        _ep("made-pendulum", "make", plugin_module),
        _ep("misnamed", "misnamed", plugin_module),
        _ep("stabilize", "clash", plugin_module),
        _ep("dict", "not_a_task", plugin_module),
        _ep("broken", "broken", plugin_module),
        _ep("missing", "nowhere", "ctrlbox_no_such_module"),
    ]
    with pytest.warns(UserWarning) as caught:
        found = plugin_tasks(eps, TASKS)
    assert sorted(found) == ["made-pendulum", "short-pendulum"]
    assert found["short-pendulum"].horizon == 50 and found["short-pendulum"].env_id == "Pendulum-v1"
    messages = sorted(str(w.message) for w in caught)
    assert len(messages) == 5
    assert any("'misnamed'" in m and "is named 'other'" in m for m in messages)
    assert any("'stabilize'" in m and "already registered" in m for m in messages)
    assert any("'dict'" in m and "is not a ctrlbox.tasks.Task" in m for m in messages)
    assert any("'broken'" in m and "not installed" in m for m in messages)
    assert any("'missing'" in m and "could not be loaded" in m for m in messages)
    assert get_task("stabilize").kind == "furuta"  # the built-in is untouched
