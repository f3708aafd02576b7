"""Rerun recordings of runs: writing them (.rrd, live viewer), reading them back, replaying them.

A run is one recording; its episodes follow each other on the ``step`` timeline. Entity tree
(row ``i`` of an episode is control step ``i``: the state *before* the step, ``states[i]``, with
the command, voltage and reward of that step; the final state ``states[T]`` is not logged):

- ``/state/{theta,alpha,theta_dot,alpha_dot}``: Scalars, plant state before each step, rad, rad/s
- ``/estimate/{theta,alpha,theta_dot,alpha_dot}``: Scalars, the state estimate the controller saw
- ``/measured/{theta,alpha}``: Scalars, the angles the encoders read, rad (sim with a sensor
  model: quantized, noisy, before the latency delay; absent when the episode has none)
- ``/input/command``: Scalars, controller command, V (before the arm limit and the clamp)
- ``/input/voltage``: Scalars, voltage that reached the motor, V
- ``/reward``: Scalars, reward of each step
- ``/timing/latency_us``: Scalars, compute time of each step, µs (when the episode has them)
- ``/handover/mode``: Scalars, index into the episode's ``mode_names``
- ``/handover/switch``: TextLog at each switch step, e.g. ``"energy→lqr"``
- ``/phase/alpha``: Points2D ``(wrap(α − π), α̇/ω0)``, upright at the origin, hanging at ±π
  (wrapped to (−π, π])
- ``/phase/alpha/trace``: LineStrips2D, the episode's whole α trajectory (cut where it wraps),
  logged at the episode's first step
- ``/phase/theta``, ``/phase/theta/trace``: the same for ``(θ, θ̇/ω0)`` (no wrapping)
- ``/rig``: static base box and motor shaft, metres, Z up
- ``/rig/arm``: Transform3D per step, rotation θ about z; static arm (length Lr along +x)
- ``/rig/arm/pendulum``: Transform3D per step, translation Lr along the arm and rotation α
  about it; static pendulum (length Lp along −z: α = 0 hangs down, α = ±π is upright)
- ``/summary``: static TextDocument, the run summary as a markdown table

The phase portraits divide the rates by ``ω0 = sqrt(c4/c3)``, the pendulum's small-oscillation
frequency (10.7 rad/s for the default rig; see :func:`phase_rate_scale`): a 2D view has a square
aspect, where raw rad/s would make a sliver, and in these units small oscillations are circles and
the hanging pendulum's separatrix reaches ±2. The raw rates are under ``/state``.

Timelines: ``step`` (sequence, global over the run: ``step_offset + i``), ``time`` (duration,
seconds within the episode, so episodes overlay on it) and ``episode`` (sequence, the index).

Rerun is imported inside the functions, so ``import ctrlbox`` does not pay for it. The API used
here is rerun-sdk 0.41's; a viewer reads only recordings of its own minor version.
"""

from ctrlbox.recording.layout import (
    blueprint,
    input_axis_range,
    phase_rate_scale,
    reward_axis_range,
)
from ctrlbox.recording.plot import plot_recording
from ctrlbox.recording.reader import (
    ReplayError,
    check_recording,
    read_chunks,
    read_component,
    read_scalar_rows,
    read_scalars,
    read_summary,
    read_text_log,
    render_screenshot,
    replay,
)
from ctrlbox.recording.writer import (
    STATE_NAMES,
    Recorder,
    RecordingError,
    viewer_executable,
    wrap_upright,
)

__all__ = [
    "STATE_NAMES",
    "Recorder",
    "RecordingError",
    "ReplayError",
    "blueprint",
    "check_recording",
    "input_axis_range",
    "phase_rate_scale",
    "plot_recording",
    "read_chunks",
    "read_component",
    "read_scalar_rows",
    "read_scalars",
    "read_summary",
    "read_text_log",
    "render_screenshot",
    "replay",
    "reward_axis_range",
    "viewer_executable",
    "wrap_upright",
]
