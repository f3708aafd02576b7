"""The grid's engines: a local process pool, or Ray tasks; both run :func:`grid.run_cell`.

``local``: ``workers`` spawned processes, one torch thread each. ``ray``: each cell a Ray task
(``num_cpus=1``, ``num_gpus=1`` on CUDA) on a local Ray (``ray.init(num_cpus=workers)``, every
Ray process listening on 127.0.0.1 only) or on the cluster at ``ray_address``.

No process the grid starts outlives it, however it ends:

- SIGINT and SIGTERM end the grid through KeyboardInterrupt: the pool's workers are killed (a
  worker ignores SIGINT: the grid decides) and Ray is shut down (its tasks cancelled, its
  processes ended) before the grid exits;
- a pool worker asks the kernel for SIGKILL when the grid dies (``PR_SET_PDEATHSIG``, on Linux)
  and then checks that its parent is still the grid: the grid may have died during the
  seconds the worker takes to start, before the request, and then no signal comes. A thread of
  the worker compares its parent with the grid's pid every second as well (the kernel's signal
  is tied to the thread that started the worker, and exists only on Linux);
- a watchdog process (Linux) notes the grid's descendants twice a second and, when the grid dies
  (its pipe to the watchdog closes without the grid's last word), SIGKILLs those still running. On
  SIGKILL of the grid, Ray's own fate sharing ends its GCS and raylet at once and its task
  workers within seconds, but its dashboard and runtime-env agents wait a minute on the dead GCS
  before they exit: the watchdog ends them.

The module's top imports only the standard library: the watchdog runs it from its file.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ctrlbox.analysis.grid.cells import CellJob

PARENT_POLL_S = 1.0  # a pool worker checks its parent this often
WATCHDOG_POLL_S = 0.5  # the watchdog notes the grid's descendants this often
LOOPBACK = "127.0.0.1"
GRID_ENDS_WELL = b"ends well\n"  # the grid's last word to its watchdog: nothing to kill

Done = Callable[["CellJob", "dict[str, Any] | None", "str | None"], None]


class EngineError(Exception):
    """An engine could not start (the message says what to do)."""


def run_jobs(
    jobs: list[CellJob],
    engine: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    on_done: Done | None = None,
    pack: int = 1,
) -> list[tuple[CellJob, dict[str, Any] | None, str | None]]:
    """Run ``jobs``; ``on_done(job, result, error)`` as each finishes. A failed cell is reported
    with its error and the others go on; a cell that another grid trains, or finished meanwhile,
    is reported with the result ``{"skipped": why}``. ``pack``: up to that many cells of one
    shape train in one worker as one ensemble (:func:`~ctrlbox.analysis.grid.cells.pack_jobs`);
    a pack's cells finish together, and a failed pack reports its error for each."""
    done: list[tuple[CellJob, dict[str, Any] | None, str | None]] = []

    def finish(job: CellJob, result: dict[str, Any] | None, error: str | None) -> None:
        done.append((job, result, error))
        if on_done is not None:
            on_done(job, result, error)

    if not jobs:
        return done
    if engine not in ("local", "ray"):
        raise ValueError(f"unknown engine {engine!r}; valid engines: local, ray")
    from ctrlbox.analysis.grid.cells import pack_jobs

    packs = pack_jobs(jobs, pack)
    with _watchdog():
        if engine == "local":
            _run_local(packs, workers, finish)
        else:
            _run_ray(packs, workers, ray_address, finish)
    return done


def _finish_pack(
    pack: tuple[CellJob, ...], get: Callable[[], list], finish: Done, cut: int | None = None
) -> None:
    """Report each cell of a finished pack: its result, or the pack's error (``cut`` to so many
    characters)."""
    try:
        results = get()
    except Exception as exc:  # one pack's failure must not stop the grid
        for job in pack:
            finish(job, None, f"{type(exc).__name__}: {str(exc)[:cut]}")
        return
    for job, result in zip(pack, results, strict=True):
        finish(job, result, None)


# ---------------------------------------------------------------------- local pool


def _run_local(packs: list[tuple[CellJob, ...]], workers: int, finish: Done) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from ctrlbox.analysis.grid.cells import run_pack

    # Workers are started by submit(), in this (the main) thread: the kernel's parent-death
    # signal is tied to the thread that started a process.
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=mp.get_context("spawn"),
        initializer=_pool_init,
        initargs=(os.getpid(),),
    )
    try:
        futures = {pool.submit(run_pack, pack): pack for pack in packs}
        for future in as_completed(futures):
            _finish_pack(futures[future], future.result, finish)
    except BaseException:  # KeyboardInterrupt (SIGINT, SIGTERM) or a failure of our own
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            with contextlib.suppress(OSError):
                process.kill()  # the cells resume where they saved last
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _pool_init(grid_pid: int) -> None:
    end_with_parent(grid_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the grid, which ends us
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def end_with_parent(parent: int) -> None:
    """End this process when ``parent`` (the process that started it) ends, however it ends:
    SIGKILL from the kernel (Linux), at once if ``parent`` is gone already, and a thread that
    checks every second."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1  # linux/prctl.h
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # it died before the request: no signal will come
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="end-with-grid", daemon=True).start()


# ---------------------------------------------------------------------- Ray


def _run_ray(
    packs: list[tuple[CellJob, ...]], workers: int, ray_address: str | None, finish: Done
) -> None:
    try:
        import ray  # is it installed?
    except ImportError:
        raise EngineError(
            "--engine ray needs Ray, which is not installed: pip install 'ctrlbox[analysis]' "
            "(or use --engine local)"
        ) from None
    from ctrlbox.analysis.grid.cells import run_pack

    with _local_ray(workers) if not ray_address else _cluster_ray(ray_address) as ray:
        gpus = 1 if packs[0][0].device == "cuda" else 0
        remote = ray.remote(num_cpus=1, num_gpus=gpus, max_retries=0)(run_pack)
        pending = {remote.remote(pack): pack for pack in packs}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:  # RayTaskError and kin: reported for each of its cells
                    _finish_pack(pending.pop(ref), lambda ref=ref: ray.get(ref), finish, 300)
        except BaseException:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise


@contextlib.contextmanager
def _ray_signals() -> Iterator[None]:
    """Keep this process's SIGTERM handler through ``ray.init``: Ray replaces it (with one that
    exits at once, skipping the grid's own ending); a SIGTERM during the init itself (Ray's
    handler: ``sys.exit(SIGTERM)``) goes to this process's handler after all."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    try:
        yield
    except SystemExit as exc:
        if exc.code != signal.SIGTERM:
            raise
        if callable(previous):
            previous(signal.SIGTERM, None)  # e.g. the command line's: KeyboardInterrupt
        raise KeyboardInterrupt from None
    finally:
        if main and previous is not None:
            signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _local_ray(workers: int) -> Iterator[Any]:
    """A local Ray of ``workers`` CPUs whose processes all listen on 127.0.0.1 only, shut down
    on leaving.

    Ray binds its GCS, raylet, object manager and workers to every interface unless the node's
    address is the loopback one, and ``_node_ip_address="127.0.0.1"`` alone is not enough: Ray
    swaps a loopback address for the machine's own, except in its local-only mode (the one it
    uses on macOS and Windows), chosen by ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``. That variable
    is read when Ray is imported, so its constant is set too (Ray may be imported already), and
    both are put back after the shutdown. The dashboard is off; its host would be 127.0.0.1.
    """
    env_name = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
    env_before = os.environ.get(env_name)
    os.environ[env_name] = "0"  # the Ray processes started here inherit it
    import ray
    from ray._private import ray_constants

    constant_before = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        with _ray_signals():
            ray.init(
                num_cpus=workers,
                log_to_driver=False,
                include_dashboard=False,
                _node_ip_address=LOOPBACK,
            )
        node_ip = ray.util.get_node_ip_address()
        if node_ip != LOOPBACK:
            raise EngineError(
                f"the local Ray (version {ray.__version__}) listens on {node_ip}, not on "
                f"{LOOPBACK} only; nothing was run: use --engine local, or a Ray cluster of your "
                "own with --ray-address"
            )
        yield ray
    finally:
        ray.shutdown()
        if constant_before is not None:
            ray_constants.ENABLE_RAY_CLUSTER = constant_before
        if env_before is None:
            os.environ.pop(env_name, None)
        else:
            os.environ[env_name] = env_before


@contextlib.contextmanager
def _cluster_ray(address: str) -> Iterator[Any]:
    """The Ray cluster at ``address`` (what it exposes is the cluster's own configuration)."""
    import ray

    try:
        with _ray_signals():
            try:
                ray.init(address=address, log_to_driver=False)
            except (ConnectionError, ValueError) as exc:
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise EngineError(
                    f"cannot join the Ray cluster at {address!r} ({first[:200]}); nothing was "
                    "run: check --ray-address (e.g. auto, or HOST:PORT of its head)"
                ) from None
        yield ray
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------- the watchdog


@contextlib.contextmanager
def _watchdog() -> Iterator[None]:
    """A process that ends this one's descendants if this one dies (see the module's doc)."""
    if not sys.platform.startswith("linux"):  # it reads /proc
        yield
        return
    boot = (
        "import importlib.util as u, sys; "
        "s = u.spec_from_file_location('_ctrlbox_grid_watchdog', sys.argv[1]); "
        "m = u.module_from_spec(s); s.loader.exec_module(m); m.watch_grid(int(sys.argv[2]))"
    )
    try:
        proc = subprocess.Popen(
            [sys.executable, "-c", boot, __file__, str(os.getpid())],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            close_fds=True,
        )
    except OSError:  # no watchdog: the other layers still hold
        yield
        return
    try:
        yield
    finally:
        with contextlib.suppress(OSError):  # the grid lives: the watchdog leaves quietly
            proc.stdin.write(GRID_ENDS_WELL)
            proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _processes() -> dict[int, tuple[int, str]]:
    """Every process: pid -> (parent pid, start time), from /proc; zombies left out."""
    out: dict[int, tuple[int, str]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] not in (b"Z", b"X"):
            out[int(name)] = (int(fields[1]), fields[19].decode())
    return out


def _descendants(roots: set[int], table: dict[int, tuple[int, str]]) -> dict[int, str]:
    """The descendants of ``roots`` in ``table``: pid -> start time."""
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    out: dict[int, str] = {}
    todo = list(roots)
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in out:
                out[child] = table[child][1]
                todo.append(child)
    return out


def watch_grid(grid: int) -> None:
    """The watchdog's main (a process of its own; standard library only): until its stdin ends,
    note ``grid``'s descendants; then, if ``grid`` is gone, SIGKILL those still running (the
    same pid with the same start time), and their descendants."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # these end the grid, which ends its processes
    me = os.getpid()
    seen: dict[int, str] = {}
    stdin = sys.stdin.fileno()
    said = b""
    while True:
        table = _processes()
        seen = {p: t for p, t in seen.items() if table.get(p, (0, ""))[1] == t}
        seen.update(_descendants({grid}, table))
        seen.pop(me, None)
        ready, _, _ = select.select([stdin], [], [], WATCHDOG_POLL_S)
        if ready:
            data = os.read(stdin, 4096)
            if not data:
                break
            said += data
    # The grid's word, not getppid(): a killed grid's pipe closes before its children are
    # given to another parent, so the watchdog may still see the dead grid as its parent.
    if said.endswith(GRID_ENDS_WELL):  # it has ended its processes itself
        return
    for _ in range(3):  # again for what was started meanwhile
        table = _processes()
        alive = {p for p, t in seen.items() if table.get(p, (0, ""))[1] == t}
        targets = alive | set(_descendants(alive, table))
        targets.discard(me)
        if not targets:
            return
        for pid in targets:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        seen = {p: table[p][1] for p in targets if p in table}
        time.sleep(0.1)
