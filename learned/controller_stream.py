"""The streaming step of the learned controllers (``-o streaming=true``, DLSTM only): the LSTM
state (h, c) carried from step to step, one (R̂, s, a) triple fed a step, in torch or in ONNX
Runtime (graphs made of the loaded weights at the first reset, run through IO bindings on the
buffers made at each reset). Mixed into
:class:`ctrlbox.learned.controller.LearnedController`, whose attributes it reads (``model``,
``config``, ``options``, ``_return_to_go``, ``_t``, ``_inference``).
"""

from __future__ import annotations

import numpy as np

from ctrlbox.controllers.base import ControllerError


class StreamingStep:
    """``_check_streaming`` at construction, ``_reset_stream`` at reset, ``_stream`` a step."""

    def _check_streaming(self, opts) -> None:
        """Refuse ``streaming=true`` where there is no LSTM state to carry, with the reason."""
        if self.kind != "dlstm":
            raise ControllerError(
                f"streaming=true is a Decision LSTM mode (its LSTM state carried from step to "
                f"step); {self.name} has no recurrent state: use the dlstm controller or drop it"
            )
        if getattr(self.config, "compat", "paper") == "release":
            raise ControllerError(
                "streaming=true: this checkpoint is the released DLSTM (compat=release), whose "
                "LSTM recurs across the batch, not over time: it has no state to carry"
            )

    def _reset_stream(self, B: int, S: int) -> None:
        """Zero state and the step's buffers for B episodes of S-dimensional observations."""
        torch = self._torch
        self._stream_state = np.zeros((B, S), np.float32)
        self._stream_rtg = np.zeros((B, 1), np.float32)
        self._stream_t = np.zeros(B, np.int64)
        self._stream_tensors = tuple(
            torch.from_numpy(a) for a in (self._stream_rtg, self._stream_state, self._stream_t)
        )
        self._prev_action = None  # a_{t-1}, fed at step t; None: the episode's first step
        self._hc = None  # zero state
        self._stream_bound = None
        if self.options.runtime == "onnx":
            if self._stream_onnx is None or self._stream_onnx.batch != B:
                from ctrlbox.learned.export import ExportError
                from ctrlbox.learned.export_streaming import StreamingOnnx

                try:
                    self._stream_onnx = StreamingOnnx(self.model, B)
                except ExportError as exc:
                    raise ControllerError(str(exc)) from exc
            # Bound to this reset's buffers: a step writes its inputs there and runs.
            self._stream_bound = self._stream_onnx.bind(
                self._stream_rtg,
                self._stream_state,
                self._stream_t,
                zero_action_inputs=self.options.zero_action_inputs,
            )

    def _stream(self, obs: np.ndarray) -> np.ndarray:
        self._stream_state[...] = obs
        self._stream_rtg[:, 0] = self._return_to_go
        self._stream_t[:] = self._t
        bound = self._stream_bound
        if bound is not None:  # ONNX Runtime, the episode's first step included
            action = bound.step()
            self._hc = bound.state()  # numpy views of the carried state
            self._prev_action = action
            return action
        torch = self._torch
        with self._inference():
            rtg, state, t = self._stream_tensors
            action, self._hc = self.model.stream_step(rtg, state, t, self._prev_action, self._hc)
            prev = action
            if self.options.zero_action_inputs:
                prev = torch.zeros_like(action)
            self._prev_action = prev
        return action.float().numpy()
