"""ctrlbox.values: the one way a value is checked, and every option record using it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ctrlbox import values
from ctrlbox.registry import (
    available_controllers,
    available_targets,
    controller_class,
    target_class,
)


@pytest.mark.parametrize(
    ("bounds", "value", "ok"),
    [
        ({"low": 0.0, "high": 1.0}, 0.0, True),
        ({"low": 0.0, "high": 1.0}, 1.0, True),
        ({"low": 0.0, "high": 1.0, "low_open": True}, 0.0, False),
        ({"low": 0.0, "high": 1.0, "high_open": True}, 1.0, False),
        ({"low": 0.0, "high": 1.0}, 1.0000001, False),
        ({"low": 0.0, "high": 1.0}, -1e-12, False),
        ({"low": 0.0}, 1e300, True),
        ({"low": 0.0}, math.inf, False),  # no upper bound still means finite
        ({"low": 0.0, "high": math.inf}, math.inf, True),  # inf allowed only when it is the bound
        ({"low": 0.0, "high": math.inf}, -math.inf, False),
        ({}, math.nan, False),
        ({}, -5.0, True),
        ({"low": 1, "high": 3}, np.int64(2), True),
        ({"low": 1, "high": 3}, np.float32(3.5), False),
        ({"choices": ("a", "b")}, "b", True),
        ({"choices": ("a", "b")}, "c", False),
        ({"low": 0.0, "size": 2}, (1.0, 2.0), True),
        ({"low": 0.0, "size": 2}, (1.0,), False),
        ({"low": 0.0, "size": 2}, (1.0, -2.0), False),
        ({"low": 0.0}, None, True),  # an optional field left out
        ({"low": 5.0}, True, True),  # booleans are not numbers here
    ],
)
def test_a_rule_accepts_exactly_its_range(bounds, value, ok):
    if ok:
        assert values.check(value, "x", **bounds) is value
    else:
        with pytest.raises(values.BadValueError, match=r"^x (must be|needs)"):
            values.check(value, "x", **bounds)


def test_messages_say_whose_value_what_it_must_be_and_what_it_was():
    cases = [
        (
            ("x", 0.0, {"low": 0.0, "high": 180.0, "low_open": True, "high_open": True}),
            "x must be in (0, 180), got 0",
        ),
        (
            ("rate", 0.0, {"low": 0.0, "high": 10.0, "low_open": True, "unit": "Hz"}),
            "rate must be in (0, 10] Hz, got 0",
        ),
        (("n", -1, {"low": 0}), "n must be >= 0, got -1"),
        (("n", math.nan, {"low": 0}), "n must be a finite number, got nan"),
        (("p", "fp16", {"choices": ("fp32", "bf16")}), "p must be one of fp32, bf16, got 'fp16'"),
        (("Q", (1.0,), {"size": 4}), "Q needs 4 values, got 1"),
    ]
    for (name, value, bounds), message in cases:
        with pytest.raises(values.BadValueError) as info:
            values.check(value, name, **bounds)
        assert str(info.value) == message


@dataclasses.dataclass(frozen=True)
class _Options(values.Checked):
    gain: float = values.field(1.0, 0.0, low_open=True)
    steps: int = values.field(3, 1, 10)
    weights: tuple[float, ...] = values.field((1.0, 2.0), 0.0, size=2)
    mode: str = values.field("fast", choices=("fast", "exact"))
    flag: bool = False
    free: float = 0.0


def test_parse_converts_strings_and_checks_each_field_on_the_field():
    o = values.parse(_Options, {"gain": "2.5", "steps": "4", "weights": "3,4", "flag": "yes"}, "t")
    assert (o.gain, o.steps, o.weights, o.flag) == (2.5, 4, (3.0, 4.0), True)
    bad = {
        "gain": ("0", "option 'gain' of controller 't' must be > 0, got 0"),
        "steps": ("2.5", "option 'steps' of controller 't' expects int, got '2.5'"),
        "weights": ("1,2,3", "option 'weights' of controller 't' needs 2 values, got 3"),
        "mode": ("slow", "option 'mode' of controller 't' must be one of fast, exact"),
        "flag": ("maybe", "option 'flag' of controller 't' expects bool"),
        "free": ("inf", "option 'free' of controller 't' must be a finite number, got inf"),
        "speed": ("1", "unknown option 'speed' for controller 't'; valid options: gain, steps"),
    }
    for key, (text, message) in bad.items():
        with pytest.raises(values.BadValueError) as info:
            values.parse(_Options, {key: text}, "t")
        assert str(info.value).startswith(message), str(info.value)


def test_building_a_record_directly_checks_it_too():
    with pytest.raises(values.BadValueError, match="steps must be in"):
        _Options(steps=0)
    with pytest.raises(values.BadValueError, match="free must be a finite number"):
        _Options(free=math.nan)


def test_parse_raises_the_callers_error_class():
    from ctrlbox.controllers.base import ControllerError

    with pytest.raises(ControllerError):
        values.parse(_Options, {"gain": "-1"}, "t", error=ControllerError)


def test_as_rows_views_vectors_as_batches_and_names_a_wrong_shape():
    assert values.as_rows([1, 2, 3], 3).shape == (1, 3)
    assert values.as_rows(np.zeros((5, 3)), 3).shape == (5, 3)
    with pytest.raises(values.BadValueError, match=r"state must have shape \(4,\) or \(B, 4\), "):
        values.as_rows(np.zeros(3), 4)


def _records() -> dict[str, type]:
    """Every option record of the project: the registered controllers' and targets' Options, and
    the records behind the commands' flags."""
    from ctrlbox.controllers.handover import HandoverOptions
    from ctrlbox.model.params import FurutaParams
    from ctrlbox.targets.base import SensorModel

    found = {"HandoverOptions": HandoverOptions, "FurutaParams": FurutaParams}
    found["SensorModel"] = SensorModel
    for name in available_controllers():
        options = getattr(controller_class(name), "Options", None)
        if dataclasses.is_dataclass(options):
            found[f"controller {name}"] = options
    for name in available_targets():
        options = getattr(target_class(name), "Options", None)
        if dataclasses.is_dataclass(options):
            found[f"target {name}"] = options
    try:
        from ctrlbox.hw.emulator_config import EmulatorConfig
        from ctrlbox.learned.models import BCConfig, DLSTMConfig, DTConfig
        from ctrlbox.learned.ppo import PPOConfig
        from ctrlbox.learned.train import TrainConfig
    except ImportError:  # a core-only install
        return found
    found.update(
        EmulatorConfig=EmulatorConfig,
        TrainConfig=TrainConfig,
        PPOConfig=PPOConfig,
        DTConfig=DTConfig,
        DLSTMConfig=DLSTMConfig,
        BCConfig=BCConfig,
    )
    return found


# Numbers whose every finite value is meaningful (an angle offset, a target, a reference energy).
UNBOUNDED = {
    ("controller pendulum-energy", "Er"),
    ("controller dt", "target_return"),
    ("controller dlstm", "target_return"),
    ("controller bc", "target_return"),
    ("EmulatorConfig", "alpha_offset"),
    ("EmulatorConfig", "seed"),
    ("DTConfig", "timestep_init"),
    ("DLSTMConfig", "timestep_init"),
}


def test_every_number_of_every_option_record_has_its_range_on_the_field():
    records = _records()
    assert {"controller lqr", "controller mpc", "SensorModel", "FurutaParams"} <= set(records)
    missing, unchecked = [], []
    required = {"model": "bc", "dataset": "d", "out": "o"}  # TrainConfig's
    for owner, record in records.items():
        for f in dataclasses.fields(record):
            default = f.default if f.default is not dataclasses.MISSING else None
            numeric = isinstance(default, int | float | tuple) and not isinstance(default, bool)
            rule = f.metadata.get("ctrlbox")
            if numeric and rule is None and (owner, f.name) not in UNBOUNDED:
                missing.append(f"{owner}.{f.name}")
            if numeric and not isinstance(default, tuple):
                given = {k: v for k, v in required.items() if k in record.__dataclass_fields__}
                try:  # building the record itself refuses a NaN, whatever path built it
                    record(**given, **{f.name: math.nan})
                    unchecked.append(f"{owner}.{f.name}")
                except ValueError:
                    pass
    assert not missing, f"numbers without a range on their field: {missing}"
    assert not unchecked, f"records that took NaN: {unchecked}"


def test_an_option_that_sets_a_field_has_that_fields_rule_and_default():
    from ctrlbox.targets.base import SensorModel
    from ctrlbox.targets.sim import SimOptions

    for option, field in [("sensor_noise", "noise_counts"), ("sensor_latency", "latency_steps")]:
        assert values.rule_of(SimOptions, option) == values.rule_of(SensorModel, field)
        assert getattr(SimOptions(), option) == getattr(SensorModel(), field)
    with pytest.raises(values.BadValueError, match="sensor_latency must be in \\[0, 1000\\]"):
        SimOptions(sensor_model=True, sensor_latency=1001)


def test_a_flag_and_its_field_share_one_rule():
    """The handover angle was bounded twice (180 allowed on the command line, refused by the
    supervisor); both now read the field's rule."""
    from ctrlbox.controllers.handover import HandoverOptions

    rule = values.rule_of(HandoverOptions, "handover_angle")
    with pytest.raises(values.BadValueError):
        HandoverOptions(handover_angle=180.0)
    assert rule.problem(180.0) is not None and rule.problem(179.0) is None
