"""Deployment: a checkpoint's ``act`` as an ONNX graph, and a policy that runs it with ONNX Runtime.

``ctrlbox export --onnx PATH`` calls :func:`export_onnx`. The graph is the model's ``act`` for
a batch of B windows (B dynamic) of a fixed K steps, the window the learned-controller adapter
keeps anyway:

========================  ===============  ========================================
input                     shape, dtype     meaning
========================  ===============  ========================================
``states``                (B, K, S) f32    states, normalized with meta's mean/std
``actions``               (B, K, A) f32    previous actions (V)
``returns_to_go``         (B, K, 1) f32    return-to-go R̂
``timesteps``             (B, K) int64     episode step of each window entry
``attention_mask``        (B, K) f32       1 for real steps, 0 for left padding
========================  ===============  ========================================

Output ``action`` (B, A) f32, in V (the released DLSTM, ``compat="release"``, keeps B = 1: its
LSTM runs along the batch). A dynamic batch lets an evaluation of B episodes make one
ONNX Runtime call a step instead of B (an export of batch 1 made ``ctrlbox eval`` of 30 DLSTM
episodes slower through ONNX Runtime than through torch: 30 calls a step, each paying the call's
overhead and a batch-1 LSTM). Files exported before that, with batch 1 fixed, still run one
window a call. Inputs a model does not read (BC reads only states and the
mask) may be pruned from the graph; :class:`OnnxPolicy` feeds what the graph asks for. The
checkpoint's kind, config and meta (normalization, task, max action) travel in the ONNX
metadata, so an ``.onnx`` file is a self-contained policy, and :class:`OnnxPolicy` needs neither
torch nor the checkpoint (this module imports torch only to export). Export is atomic and
verified: the file appears only after ONNX Runtime reproduced torch's output on random windows,
one at a time (batch 1, what a control loop runs) and as a batch of different paddings.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.atomic import file_mode

INPUTS = ("states", "actions", "returns_to_go", "timesteps", "attention_mask")
MAX_ONNX_BYTES = 1 << 30  # an export is its weights (0.6-3.2 MB here) and a graph of kB


class ExportError(Exception):
    """The export failed, or ONNX Runtime does not reproduce torch's output."""


def _act_module(model: Any) -> Any:
    """``model.act`` as a module's forward (what the exporter traces)."""
    import torch

    class Act(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, states, actions, returns_to_go, timesteps, attention_mask):
            return self.model.act(states, actions, returns_to_go, timesteps, attention_mask)

    return Act().eval()


def random_inputs(
    config: Any, seed: int = 0, n_pad: int | None = None, batch: int = 1
) -> dict[str, np.ndarray]:
    """Random inputs of ``batch`` windows of K steps, with ``n_pad`` left-padded steps.

    Parameters
    ----------
    config : DTConfig, DLSTMConfig or BCConfig
    seed : int
    n_pad : int, optional
        Padded steps at the start of the window (random if not given; with ``batch`` > 1 each
        window draws its own).
    batch : int
        Windows, stacked along the first axis.

    Returns
    -------
    dict
        name -> numpy array, as in the module's table.
    """
    if batch > 1:
        rng = np.random.default_rng(seed)
        parts = [random_inputs(config, int(rng.integers(1 << 31)), n_pad, 1) for _ in range(batch)]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rng = np.random.default_rng(seed)
    K, S, A = config.K, config.state_dim, config.act_dim
    n_pad = int(rng.integers(0, K)) if n_pad is None else n_pad
    t0 = int(rng.integers(0, getattr(config, "max_ep_len", 1500) - K + 1))
    mask = np.ones((1, K), np.float32)
    mask[:, :n_pad] = 0.0
    return {
        "states": rng.standard_normal((1, K, S)).astype(np.float32),
        "actions": rng.uniform(-5, 5, (1, K, A)).astype(np.float32),
        "returns_to_go": rng.uniform(0, 6, (1, K, 1)).astype(np.float32),
        "timesteps": np.arange(t0, t0 + K, dtype=np.int64)[None] * (mask > 0),
        "attention_mask": mask,
    }


def export_onnx(
    checkpoint_folder: str | os.PathLike,
    path: str | os.PathLike,
    *,
    atol: float = 1e-5,
    n_checks: int = 8,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Export a checkpoint's ``act`` (a dynamic batch of K-step windows) to an ONNX file.

    Parameters
    ----------
    checkpoint_folder : path
        A checkpoint written by :func:`ctrlbox.learned.checkpoint.save_checkpoint`.
    path : path
        The ``.onnx`` file to write (replaced atomically).
    atol : float
        Largest absolute difference (V) between ONNX Runtime and torch accepted.
    n_checks : int
        Random windows to compare on one at a time (batch 1); as many batches of 5 windows of
        different paddings are compared too.
    progress : callable, optional
        Called with a line at each stage (the export takes tens of seconds: a log shows it is
        alive).

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ExportError
        If the exporter fails or ONNX Runtime disagrees with torch by more than ``atol``.
    """
    import onnx
    import torch

    from ctrlbox.learned.checkpoint import checkpoint_info, load_checkpoint

    say = progress or (lambda text: None)
    say(f"loading {checkpoint_folder}")
    model, config, meta = load_checkpoint(checkpoint_folder)
    weights_sha256 = checkpoint_info(checkpoint_folder)["weights_sha256"]
    wrapper = _act_module(model)
    # The released DLSTM's LSTM runs along the batch (defect 1), and the exporter bakes that
    # length into the graph: it keeps batch 1, one window a call, as the release evaluated.
    batched = not (meta["kind"] == "dlstm" and getattr(config, "compat", "") == "release")
    # Batch 2 in the example: torch.export specializes a dimension of size 1 to a constant.
    example = tuple(
        torch.from_numpy(v)
        for v in random_inputs(config, n_pad=0, batch=2 if batched else 1).values()
    )
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    dynamic = {name: {0: batch} for name in INPUTS} if batched else None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        os.chmod(tmp, file_mode())  # mkstemp's 0600 would survive the rename: follow the umask
        say("tracing the policy with torch.onnx (tens of seconds)")
        with quiet_exporter():
            program = torch.onnx.export(
                wrapper,
                example,
                input_names=list(INPUTS),
                output_names=["action"],
                dynamic_shapes=dynamic,
                dynamo=True,
            )
        if program is None:
            raise ExportError("torch.onnx.export returned no program")
        proto = program.model_proto
        for key, value in (
            ("ctrlbox.kind", meta["kind"]),
            ("ctrlbox.config", json.dumps(dataclasses.asdict(config))),
            ("ctrlbox.meta", json.dumps(meta)),
            ("ctrlbox.weights_sha256", weights_sha256),
        ):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, tmp)
        say(f"checking ONNX Runtime against torch on {n_checks} random windows and batches")
        worst = _max_difference(wrapper, OnnxPolicy(tmp), config, n_checks)
        if not worst <= atol:
            raise ExportError(f"ONNX Runtime differs from torch by {worst:.3g} V (> {atol:g})")
        os.replace(tmp, path)
    except ExportError:
        raise
    except Exception as e:
        raise ExportError(f"exporting {checkpoint_folder} to ONNX failed: {e}") from e
    finally:
        tmp.unlink(missing_ok=True)
    return path


@contextlib.contextmanager
def quiet_exporter():
    """Hide the exporter's progress lines, warnings and log records (torchvision etc.)."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def _max_difference(wrapper: Any, policy: OnnxPolicy, config: Any, n_checks: int) -> float:
    import torch

    worst = 0.0
    for seed in range(n_checks):
        # batch 1: the control loop's call; 5: an evaluation's (exports of a dynamic batch)
        for batch in (1, 5) if policy.batched else (1,):
            inputs = random_inputs(config, seed=seed + 1, batch=batch)
            with torch.no_grad():
                ref = wrapper(*(torch.from_numpy(v) for v in inputs.values())).numpy()
            got = policy.act(**inputs)
            worst = max(worst, float(np.max(np.abs(got - ref))))
    return worst


def session_options(threads: int = 1) -> Any:
    """ONNX Runtime's session options for a control step: ``threads`` intra-op threads (1: no
    thread pool), one inter-op thread, sequential execution, no spinning (a pool's threads that
    spin between calls take the core from the rest of the loop), all graph optimizations."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


class OnnxPolicy:
    """A policy exported by :func:`export_onnx`, run by ONNX Runtime on one CPU thread.

    Parameters
    ----------
    path : path
        The ``.onnx`` file.
    threads : int
        ONNX Runtime's intra-op threads (1: a control loop wants no thread pool).

    Attributes
    ----------
    kind : str
        "dt", "dlstm" or "bc".
    config : dict
        The model's config fields (``K``, ``state_dim``, ``max_action``, ...).
    meta : dict
        The checkpoint's meta: ``state_mean``, ``state_std``, ``task``, ...
    weights_sha256 : str
        The SHA-256 of the checkpoint's weights it was exported from: compare it with
        ``checkpoint_info(folder)["weights_sha256"]`` to detect an export gone stale.
    """

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        import onnxruntime as ort

        from ctrlbox.learned.safe_read import UnusableFileError, check_file

        try:  # a folder, a device or a symlink loop is refused before ONNX Runtime opens it
            found = check_file(path, MAX_ONNX_BYTES)
        except UnusableFileError as exc:
            raise ValueError(f"ONNX model {exc}") from None
        if not found:
            raise ValueError(f"no ONNX model at {path}")
        try:
            self.session = ort.InferenceSession(
                str(path), session_options(threads), providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own classes (InvalidProtobuf, ...)
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(
                f"{path} is not an ONNX model ONNX Runtime can load ({first}): export one with "
                "`ctrlbox export --checkpoint FOLDER --onnx PATH.onnx`"
            ) from None
        props = self.session.get_modelmeta().custom_metadata_map
        self.kind: str = props.get("ctrlbox.kind", "")
        try:
            self.config: dict[str, Any] = json.loads(props.get("ctrlbox.config", "{}"))
            self.meta: dict[str, Any] = json.loads(props.get("ctrlbox.meta", "{}"))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: its ctrlbox metadata does not parse ({exc})") from None
        if not isinstance(self.config, dict) or not isinstance(self.meta, dict):
            raise ValueError(f"{path}: its ctrlbox metadata are not objects")
        self.weights_sha256: str = props.get("ctrlbox.weights_sha256", "")
        # A dynamic axis has a name (a str) for its size; an old export's batch is the int 1.
        self._inputs = {i.name: tuple(i.shape) for i in self.session.get_inputs()}
        self._dtypes = {n: np.int64 if n == "timesteps" else np.float32 for n in INPUTS}
        self.batched = all(not isinstance(shape[0], int) for shape in self._inputs.values())
        self._output = [self.session.get_outputs()[0].name]

    def act(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        returns_to_go: np.ndarray,
        timesteps: np.ndarray,
        attention_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """The actions (B, A) for the last step of each of B windows.

        Parameters
        ----------
        states : (B, K, S) float32, normalized.
        actions : (B, K, A) float32.
        returns_to_go : (B, K, 1) float32.
        timesteps : (B, K) int64.
        attention_mask : (B, K), 1 for real steps; all ones if None.

        Returns
        -------
        numpy.ndarray
            (B, A) float32, in V.
        """
        if attention_mask is None:
            attention_mask = np.ones(np.shape(timesteps), np.float32)
        return self.run(self.feed(states, actions, returns_to_go, timesteps, attention_mask))

    def feed(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        returns_to_go: np.ndarray,
        timesteps: np.ndarray,
        attention_mask: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """The inputs :meth:`run` takes, checked against the graph once (the adapter builds a
        feed for each window position at reset and passes it every step: no per-step checks).
        Arrays keep their memory where they have the graph's dtype, so a feed made of views
        follows what is written into them later."""
        given = {
            "states": states,
            "actions": actions,
            "returns_to_go": returns_to_go,
            "timesteps": timesteps,
            "attention_mask": attention_mask,
        }
        feed = {}
        for name, shape in self._inputs.items():
            value = np.asarray(given[name], dtype=self._dtypes[name])
            # The batch may be any size: a dynamic axis takes it, and run() splits a batch for an
            # old export of batch 1 into single windows.
            fixed = tuple(
                d if isinstance(d, int) and i > 0 else value.shape[i] for i, d in enumerate(shape)
            )
            if value.shape != fixed or value.ndim != len(shape):
                takes = (value.shape[0], *shape[1:]) if value.ndim else shape  # this batch's
                raise ValueError(
                    f"{name} has shape {value.shape}, the exported graph takes {takes}"
                )
            feed[name] = value
        return feed

    def binding(self, feed: dict[str, np.ndarray]) -> Any:
        """A function running ``feed`` through an ONNX Runtime IO binding: the inputs are bound
        once to the feed's memory (which must be contiguous) and the output to a buffer of its
        own, which saves the per-call conversion of the inputs (for BC at batch 1, 21 µs a call
        through ``run``, 16 µs bound). Returns the output buffer, overwritten by each call."""
        import onnxruntime as ort

        batch = next(iter(feed.values())).shape[0]
        out = np.zeros((batch, int(self.config.get("act_dim", 1))), np.float32)
        bound = self.session.io_binding()
        values = [ort.OrtValue.ortvalue_from_numpy(v) for v in feed.values()]
        for name, value in zip(feed, values, strict=True):
            bound.bind_ortvalue_input(name, value)
        bound.bind_output(self._output[0], "cpu", 0, np.float32, out.shape, out.ctypes.data)
        session = self.session

        def run() -> np.ndarray:
            session.run_with_iobinding(bound)
            return out

        run.keep = (values, out)  # the bound memory lives as long as the function
        return run

    def run(self, feed: dict[str, np.ndarray]) -> np.ndarray:
        """The actions (B, A) of a :meth:`feed`; an export of batch 1 runs one window a call."""
        batch = next(iter(feed.values())).shape[0]
        if self.batched or batch == 1:
            return self.session.run(self._output, feed)[0]
        return np.concatenate(
            [
                self.session.run(self._output, {k: v[b : b + 1] for k, v in feed.items()})[0]
                for b in range(batch)
            ]
        )


# ---------------------------------------------------------------- the streaming step
# A DLSTM's streaming step as an ONNX graph run by ONNX Runtime (-o streaming=true -o
# runtime=onnx).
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
