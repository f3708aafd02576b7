"""A DLSTM's streaming step as an ONNX graph run by ONNX Runtime (``-o streaming=true -o
runtime=onnx``); the window export is in learned/export.py."""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from ctrlbox.learned.export import ExportError, quiet_exporter, session_options

STREAM_INPUTS = ("returns_to_go", "states", "timesteps", "prev_actions", "h", "c")
FIRST_INPUTS = ("returns_to_go", "states", "timesteps")  # an episode's first step: no a_{t-1}


class StreamingOnnx:
    """A DLSTM's streaming step (:meth:`DecisionLSTM.stream_step`) as two ONNX graphs run by
    ONNX Runtime, for ``-o streaming=true -o runtime=onnx``: the step with a previous action
    (three tokens, the carried state in and out) and an episode's first step (two tokens from
    zero state).

    The graphs are made from the loaded model when the controller is built (TorchScript-based
    exporter, about 2 s each; the step is small and of fixed shape, and made from the very
    weights in use it cannot go stale) and checked against torch on random steps before they
    are used. :meth:`bind` runs them through IO bindings on fixed buffers: no conversion,
    allocation or copy of the carried state on a step.
    """

    def __init__(self, model: Any, batch: int, atol: float = 1e-5, threads: int = 1) -> None:
        import torch

        self.batch = batch
        c = model.config
        self.shape = (c.n_layer, batch, c.hidden)
        self.act_dim = c.act_dim
        example = {
            "returns_to_go": torch.zeros(batch, 1),
            "states": torch.zeros(batch, c.state_dim),
            "timesteps": torch.ones(batch, dtype=torch.long),
            "prev_actions": torch.zeros(batch, c.act_dim),
            "h": torch.zeros(*self.shape),
            "c": torch.zeros(*self.shape),
        }

        class Step(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model = model

            def forward(self, returns_to_go, states, timesteps, prev_actions, h, c):
                action, (h, c) = self.model.stream_step(
                    returns_to_go, states, timesteps, prev_actions, (h, c)
                )
                return action, h, c

        class First(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.model = model

            def forward(self, returns_to_go, states, timesteps):
                action, (h, c) = self.model.stream_step(returns_to_go, states, timesteps)
                return action, h, c

        self.session, self._names = self._session(Step(), example, STREAM_INPUTS, threads)
        self.first_session, self._first_names = self._session(
            First(), example, FIRST_INPUTS, threads
        )
        rng = np.random.default_rng(0)
        worst = 0.0
        for _ in range(4):
            args = {
                name: torch.from_numpy(rng.standard_normal(tuple(a.shape)).astype(np.float32))
                if a.dtype == torch.float32
                else torch.from_numpy(rng.integers(1, c.max_ep_len, tuple(a.shape)))
                for name, a in example.items()
            }
            first = {k: args[k] for k in FIRST_INPUTS}
            with torch.no_grad():
                want = [*Step()(**args), *First()(**first)]
            got = [*self.run(**{k: v.numpy() for k, v in args.items()})]
            got += self.run(**{k: v.numpy() for k, v in first.items()}, prev_actions=None)
            for g, w in zip(got, want, strict=True):
                worst = max(worst, float(np.abs(g - w.numpy()).max()))
        if not worst <= atol:
            raise ExportError(
                f"the streaming step in ONNX Runtime differs from torch by {worst:.3g} (> {atol:g})"
            )

    @staticmethod
    def _session(module: Any, example: dict, names: tuple[str, ...], threads: int):
        import onnxruntime as ort
        import torch

        buffer = io.BytesIO()
        try:
            with quiet_exporter(), torch.no_grad():
                torch.onnx.export(
                    module.eval(),
                    tuple(example[n] for n in names),
                    buffer,
                    input_names=list(names),
                    output_names=["action", "h_out", "c_out"],
                    dynamo=False,
                )
        except Exception as exc:
            raise ExportError(f"exporting the streaming step to ONNX failed: {exc}") from exc
        session = ort.InferenceSession(
            buffer.getvalue(), session_options(threads), providers=["CPUExecutionProvider"]
        )
        return session, [i.name for i in session.get_inputs()]  # unused inputs are pruned

    def run(
        self, returns_to_go, states, timesteps, prev_actions=None, h=None, c=None
    ) -> list[np.ndarray]:
        """``[action (B, A), h, c]`` of one step, all numpy; ``prev_actions`` None: an episode's
        first step (zero state, ``h`` and ``c`` unused)."""
        given = {"returns_to_go": returns_to_go, "states": states, "timesteps": timesteps}
        if prev_actions is None:
            return self.first_session.run(None, {n: given[n] for n in self._first_names})
        given.update(prev_actions=prev_actions, h=h, c=c)
        return self.session.run(None, {name: given[name] for name in self._names})

    def bind(
        self,
        returns_to_go: np.ndarray,
        states: np.ndarray,
        timesteps: np.ndarray,
        zero_action_inputs: bool = False,
    ) -> BoundStream:
        """The step bound to the caller's input buffers (written before each step, read in
        place) and to buffers of its own for the action and the carried state."""
        return BoundStream(self, returns_to_go, states, timesteps, zero_action_inputs)


class BoundStream:
    """:class:`StreamingOnnx` through IO bindings: the carried state lives in two buffers that
    the step alternates between (step n reads parity n mod 2 and writes the other), and the
    action a step writes is the previous action the next step reads."""

    def __init__(
        self,
        stream: StreamingOnnx,
        returns_to_go: np.ndarray,
        states: np.ndarray,
        timesteps: np.ndarray,
        zero_action_inputs: bool,
    ) -> None:
        import onnxruntime as ort

        B, A = stream.batch, stream.act_dim
        self.actions = [np.zeros((B, A), np.float32) for _ in range(2)]
        self.h = [np.zeros(stream.shape, np.float32) for _ in range(2)]
        self.c = [np.zeros(stream.shape, np.float32) for _ in range(2)]
        zeros = np.zeros((B, A), np.float32)
        given = {"returns_to_go": returns_to_go, "states": states, "timesteps": timesteps}
        for name, value in given.items():
            if not value.flags.c_contiguous:
                raise ValueError(f"the streaming step's {name} buffer must be contiguous")
        values: dict[int, Any] = {}  # id -> OrtValue, one per buffer, kept alive with the binding

        def ortvalue(array: np.ndarray) -> Any:
            if id(array) not in values:
                values[id(array)] = (ort.OrtValue.ortvalue_from_numpy(array), array)
            return values[id(array)][0]

        def binding(session, names, inputs, outputs):
            bound = session.io_binding()
            for name in names:
                bound.bind_ortvalue_input(name, ortvalue(inputs[name]))
            for name, array in zip(("action", "h_out", "c_out"), outputs, strict=True):
                bound.bind_ortvalue_output(name, ortvalue(array))
            return bound

        self._first = binding(
            stream.first_session,
            stream._first_names,
            given,
            (self.actions[0], self.h[1], self.c[1]),
        )
        self._steps = []
        for p in range(2):  # parity p: reads h[p], c[p] and a[1 - p]; writes a[p], h[1-p], c[1-p]
            inputs = {
                **given,
                "prev_actions": zeros if zero_action_inputs else self.actions[1 - p],
                "h": self.h[p],
                "c": self.c[p],
            }
            outputs = (self.actions[p], self.h[1 - p], self.c[1 - p])
            self._steps.append(binding(stream.session, stream._names, inputs, outputs))
        self._values = values
        self._run = stream.session.run_with_iobinding
        self._run_first = stream.first_session.run_with_iobinding
        self.n = 0  # steps since the episode's start

    def reset(self) -> None:
        """A new episode: the next step is a first step (zero state)."""
        self.n = 0

    def step(self) -> np.ndarray:
        """Run one step on what the input buffers hold now; the action (B, A), a buffer that
        the step after next overwrites."""
        n = self.n
        if n == 0:
            self._run_first(self._first)
            p = 0
        else:
            p = n & 1
            self._run(self._steps[p])
        self.n = n + 1
        return self.actions[p]

    def state(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The carried (h, c) after the last step (None before an episode's first)."""
        if self.n == 0:
            return None
        p = 1 - ((self.n - 1) & 1)  # where the last step wrote (the first step: as parity 0)
        return self.h[p], self.c[p]
