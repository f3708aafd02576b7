"""The streaming step of the learned controllers (``-o streaming=true``, DLSTM only): the LSTM
state (h, c) carried from step to step, one (R̂, s, a) triple fed a step, in torch or in ONNX
Runtime (a graph made of the loaded weights at reset). Mixed into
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
        if self.options.runtime == "onnx" and (
            self._stream_onnx is None or self._stream_onnx.batch != B
        ):
            from ctrlbox.learned.export import ExportError
            from ctrlbox.learned.export_streaming import StreamingOnnx

            try:
                self._stream_onnx = StreamingOnnx(self.model, B)
            except ExportError as exc:
                raise ControllerError(str(exc)) from exc

    def _stream(self, obs: np.ndarray) -> np.ndarray:
        torch = self._torch
        self._stream_state[...] = obs
        self._stream_rtg[:, 0] = self._return_to_go
        self._stream_t[:] = self._t
        if self._stream_onnx is not None and self._prev_action is not None:
            h, c = self._hc  # numpy here, as the previous action
            action, h, c = self._stream_onnx.run(
                self._stream_rtg, self._stream_state, self._stream_t, self._prev_action, h, c
            )
            self._hc = (h, c)
            self._prev_action = np.zeros_like(action) if self.options.zero_action_inputs else action
            return action
        with self._inference():
            rtg, state, t = self._stream_tensors
            action, self._hc = self.model.stream_step(rtg, state, t, self._prev_action, self._hc)
            prev = action
            if self.options.zero_action_inputs:
                prev = torch.zeros_like(action)
            self._prev_action = prev
        if self._stream_onnx is not None:  # the first step ran in torch: ONNX Runtime goes on
            self._hc = tuple(v.numpy() for v in self._hc)
            self._prev_action = self._prev_action.numpy()
        return action.float().numpy()
