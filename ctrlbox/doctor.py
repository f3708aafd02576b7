"""``ctrlbox doctor``: what this machine can do, and what to install for the rest.

Each check answers ``ok``, ``warning`` (works, but not as well as it could, or nothing is there to
use, such as no serial port) or ``missing`` (something to install or to allow), with what it
found and the fix. The viewer probes (a Vulkan instance with a device, a headless Chromium that
renders a page) live here and the viewer tests use them through ``tests/viewer_deps.py``, so the
doctor and the tests' skips answer from the same check. The probes run in child processes under
a time limit: a broken driver may crash or hang the process that loads it.

Nothing here imports ``ctrlbox.hw``, ``ctrlbox.learned`` or ``ctrlbox.analysis`` at module level;
the checks that need them import them inside a ``try`` and report ``missing`` when they cannot.
"""

from __future__ import annotations

import contextlib
import glob
import grp
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Annotated

import typer

STATUSES = ("ok", "warning", "missing")
HINT = "make browser-deps (Debian: mesa-vulkan-drivers libvulkan1 chromium)"
FIRMWARE_DEPS = "make -s -C hw/firmware deps (Debian: gcc-avr avr-libc simavr libsimavr-dev)"
CPUINFO = Path("/proc/cpuinfo")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
SERIAL_PATTERNS = ("ttyUSB*", "ttyACM*", "serial/by-id/*")
# The doctor waits less than the tests' guards: it is a report, not a reason to skip.
DOCTOR_VULKAN_TIMEOUT_S = 20.0
DOCTOR_CHROMIUM_TIMEOUT_S = 30.0


@dataclass
class Check:
    """One line of the report: ``status`` is ok, warning or missing."""

    name: str
    status: str
    found: str
    fix: str = ""

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {self.status!r}")


# ------------------------------------------------------------------------------- bounded children
def _run_bounded(
    command: list[str], timeout: float, env: Mapping[str, str] | None = None
) -> tuple[int, str, str] | None:
    """(returncode, stdout, stderr) of ``command``, or None when it ran past ``timeout`` seconds.

    The child gets a session of its own, so on timeout its whole process group is killed (a
    browser leaves helper processes behind otherwise). OSError (not executable) propagates.
    """
    proc = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
        env=dict(env) if env is not None else None,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return None
    finally:
        if proc.poll() is None:  # an interrupt while waiting: no child left behind
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    # The group's other members (a browser's helpers) go with it once the leader is done.
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    return proc.returncode, out, err


# ------------------------------------------------------------------------------------ the probes
# vkCreateInstance with an empty VkInstanceCreateInfo, then vkEnumeratePhysicalDevices: prints
# the number of devices (0 when the loader finds no ICD, or no ICD has a device), then a line per
# device: its name and type, from VkPhysicalDeviceProperties (deviceType at byte 16, deviceName
# at byte 20, 256 chars; the struct is under 1 KiB, read into a 4 KiB buffer).
_VULKAN_PROBE = r"""
import ctypes, ctypes.util, sys
name = ctypes.util.find_library("vulkan") or "libvulkan.so.1"
try:
    vk = ctypes.CDLL(name)
except OSError as exc:
    print("no Vulkan loader (libvulkan1):", exc); sys.exit(3)
class CreateInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_int32), ("pNext", ctypes.c_void_p),
                ("flags", ctypes.c_uint32), ("pApplicationInfo", ctypes.c_void_p),
                ("enabledLayerCount", ctypes.c_uint32), ("ppEnabledLayerNames", ctypes.c_void_p),
                ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]
info = CreateInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
instance = ctypes.c_void_p()
rc = vk.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(instance))
if rc != 0:
    print(f"vkCreateInstance failed ({rc}): no Vulkan driver"); sys.exit(4)
count = ctypes.c_uint32(0)
rc = vk.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), None)
names = []
if rc == 0 and count.value:
    devices = (ctypes.c_void_p * count.value)()
    if vk.vkEnumeratePhysicalDevices(instance, ctypes.byref(count), devices) in (0, 5):
        kinds = {1: "integrated", 2: "discrete", 3: "virtual", 4: "cpu"}
        for device in devices[: count.value]:
            props = ctypes.create_string_buffer(4096)
            vk.vkGetPhysicalDeviceProperties(ctypes.c_void_p(device), props)
            kind = int.from_bytes(props.raw[16:20], "little")
            label = props.raw[20:276].split(b"\0")[0].decode(errors="replace")
            names.append(f"{label} [{kinds.get(kind, 'other')}]")
vk.vkDestroyInstance(instance, None)
print(count.value if rc == 0 else 0)
for label in names:
    print(label)
"""


def vulkan_device(env: Mapping[str, str] | None = None, timeout: float = 60.0) -> tuple[bool, str]:
    """(True, "N Vulkan device(s): NAME [type]") when a Vulkan instance sees a device.

    The probe runs in a child process with ``env`` (e.g. ``VK_ICD_FILENAMES``), for at most
    ``timeout`` seconds.
    """
    try:
        done = _run_bounded([sys.executable, "-c", _VULKAN_PROBE], timeout, env)
    except OSError as exc:
        return False, f"the Vulkan probe did not start: {exc}"
    if done is None:
        return False, f"the Vulkan probe hung for {timeout:g} s"
    code, out, err = done
    lines = out.strip().splitlines()
    first = lines[0] if lines else ""
    if code == 0 and first.isdigit() and int(first) > 0:
        devices = ", ".join(lines[1:])
        return True, f"{first} Vulkan device(s)" + (f": {devices}" if devices else "")
    if code == 0:
        return False, "a Vulkan loader but no device (no driver: mesa-vulkan-drivers)"
    return False, first or f"the Vulkan probe failed (rc {code}): {err.strip()[-200:]}"


def chromium_binary(path: str | None = None) -> str | None:
    """The Chromium on ``path`` (default: ``PATH``), or None."""
    return shutil.which("chromium", path=path) or shutil.which("chromium-browser", path=path)


def chromium_starts(
    binary: str | None, timeout: float = 90.0, env: Mapping[str, str] | None = None
) -> tuple[bool, str]:
    """(True, binary) when headless Chromium starts and renders a page to its DOM in time."""
    if binary is None:
        return False, "no Chromium on PATH"
    cmd = [binary, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"]
    cmd += ["--dump-dom", "data:text/html,<p id=probe>ctrlbox-probe</p>"]
    try:
        done = _run_bounded(cmd, timeout, env)
    except OSError as exc:
        return False, f"{binary} did not start headless: {exc}"
    if done is None:
        return False, f"{binary} did not start headless within {timeout:g} s"
    code, out, err = done
    if code == 0 and "ctrlbox-probe" in out:
        return True, binary
    return False, f"{binary} did not render a page (rc {code}): {err.strip()[-200:]}"


# ------------------------------------------------------------------------------------ the checks
def _version_of(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def check_cpu(cpuinfo: Path = CPUINFO) -> Check:
    """The CPU's model and whether it has bf16 units (AVX-512 bf16 or AMX, /proc/cpuinfo)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError as exc:
        return Check("cpu", "missing", f"cannot read {cpuinfo}: {exc.strerror or exc}", "")
    model = next(
        (
            line.split(":", 1)[1].strip()
            for line in text.splitlines()
            if line.startswith("model name")
        ),
        platform.processor() or "unknown model",
    )
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    have = [f for f in BF16_FLAGS if f in flags]
    cores = os.cpu_count() or 0
    if have:
        return Check("cpu", "ok", f"{model}, {cores} cores, bf16 units: {', '.join(have)}")
    return Check(
        "cpu",
        "warning",
        f"{model}, {cores} cores, no bf16 units (neither {' nor '.join(BF16_FLAGS)})",
        "none (the hardware): bf16 is emulated here, training runs in fp32",
    )


def check_torch(env: Mapping[str, str]) -> Check:
    """torch's version and its thread count (torch.get_num_threads, OMP_NUM_THREADS)."""
    try:
        import torch
    except Exception as exc:  # ImportError, or a broken build failing at import
        return Check(
            "torch",
            "missing",
            f"not importable ({exc})",
            "make setup, or: pip install torch==2.13.0",
        )
    omp = env.get("OMP_NUM_THREADS")
    found = f"{torch.__version__}, {torch.get_num_threads()} threads"
    found += f" (OMP_NUM_THREADS={omp})" if omp else " (OMP_NUM_THREADS unset)"
    return Check("torch", "ok", found)


def _best_ms(fn: Callable[[], object], repeats: int = 5) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def check_bf16_matmul(size: int = 256) -> Check:
    """Whether a matmul under ``torch.autocast("cpu", dtype=torch.bfloat16)`` runs and yields bf16,
    timed against fp32 (best of 5 of a ``size`` x ``size`` product)."""
    try:
        import torch
    except Exception:
        return Check(
            "bf16 autocast", "missing", "no torch", "make setup, or: pip install torch==2.13.0"
        )
    try:
        a = torch.randn(size, size)
        b = torch.randn(size, size)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = a @ b
            bf16_ms = _best_ms(lambda: a @ b)
        fp32_ms = _best_ms(lambda: a @ b)
    except Exception as exc:
        return Check(
            "bf16 autocast", "warning", f"a bf16 autocast matmul failed: {exc}", "use fp32"
        )
    if out.dtype != torch.bfloat16:
        return Check("bf16 autocast", "warning", f"autocast gave {out.dtype}, not bf16", "use fp32")
    found = f"runs: {size}² matmul bf16 {bf16_ms:.2f} ms, fp32 {fp32_ms:.2f} ms"
    return Check("bf16 autocast", "ok", found)


CHECK_GROUP = "ctrlbox.checks"  # entry points: checks a plugin room adds, () -> Check


def plugin_checks() -> list[Check]:
    """The checks the plugin rooms register (group ``ctrlbox.checks``), by name; one that cannot
    be loaded or run is reported as missing, naming the extra to install."""
    from importlib.metadata import entry_points

    out = []
    for ep in sorted(entry_points(group=CHECK_GROUP), key=lambda e: e.name):
        try:
            out.append(ep.load()())
        except Exception as exc:
            room = ep.value.split(":")[0].split(".")[1] if ep.value.count(".") else ep.value
            out.append(
                Check(ep.name, "missing", f"{ep.value} not usable ({exc})",
                      f"pip install -e '.[{room}]'")
            )  # fmt: skip
    return out


def check_vulkan(env: Mapping[str, str], timeout: float = DOCTOR_VULKAN_TIMEOUT_S) -> Check:
    found, why = vulkan_device(env, timeout=timeout)
    if found:
        return Check("vulkan (replay --screenshot)", "ok", why)
    fix = "make browser-deps (Debian: mesa-vulkan-drivers libvulkan1); or use replay --plot"
    return Check("vulkan (replay --screenshot)", "missing", why, fix)


def check_chromium(env: Mapping[str, str], timeout: float = DOCTOR_CHROMIUM_TIMEOUT_S) -> Check:
    started, why = chromium_starts(chromium_binary(env.get("PATH")), timeout=timeout, env=env)
    if started:
        return Check("chromium (web viewer)", "ok", f"{why} starts headless")
    return Check("chromium (web viewer)", "missing", why, "make browser-deps (Debian: chromium)")


def check_avr_gcc(env: Mapping[str, str]) -> Check:
    """avr-gcc, which builds the firmware (hw/firmware)."""
    binary = shutil.which("avr-gcc", path=env.get("PATH"))
    if binary is None:
        return Check("avr-gcc (firmware)", "missing", "no avr-gcc on PATH", FIRMWARE_DEPS)
    try:
        done = _run_bounded([binary, "--version"], 10.0, env)
    except OSError as exc:
        return Check(
            "avr-gcc (firmware)", "missing", f"{binary} does not run: {exc}", FIRMWARE_DEPS
        )
    first = done[1].splitlines()[0] if done is not None and done[1] else binary
    return Check("avr-gcc (firmware)", "ok", f"{first} ({binary})")


def check_simavr(env: Mapping[str, str]) -> Check:
    """simavr, which runs the firmware on the simulated bench: the bench links libsimavr (found
    through pkg-config, as hw/firmware/Makefile does)."""
    name = "simavr (firmware bench)"
    pkg_config = shutil.which("pkg-config", path=env.get("PATH"))
    binary = shutil.which("simavr", path=env.get("PATH"))
    if pkg_config is None:
        found = "no pkg-config on PATH to find libsimavr"
        return Check(
            name, "missing", found + (f" (a simavr at {binary})" if binary else ""), FIRMWARE_DEPS
        )
    try:
        done = _run_bounded([pkg_config, "--modversion", "simavr", "simavrparts"], 10.0, env)
    except OSError as exc:
        return Check(name, "missing", f"{pkg_config} does not run: {exc}", FIRMWARE_DEPS)
    if done is None or done[0] != 0:
        return Check(
            name, "missing", "pkg-config finds no simavr/simavrparts (libsimavr-dev)", FIRMWARE_DEPS
        )
    version = done[1].split()[0] if done[1].split() else "?"
    return Check(name, "ok", f"libsimavr {version}" + (f", {binary}" if binary else ""))


def check_serial(dev: Path = Path("/dev")) -> Check:
    """Serial ports (a rig on USB) and whether this user may open them (read and write)."""
    name = "serial ports (--target hw)"
    ports = sorted({p for pattern in SERIAL_PATTERNS for p in glob.glob(str(Path(dev) / pattern))})
    if not ports:
        return Check(
            name, "warning", f"none ({', '.join(str(Path(dev) / p) for p in SERIAL_PATTERNS)})",
            "plug in the rig over USB; without one `ctrlbox emulate` makes a virtual port",
        )  # fmt: skip
    usable = [p for p in ports if os.access(p, os.R_OK | os.W_OK)]
    denied = [p for p in ports if p not in usable]
    found = ", ".join(f"{p} ({'rw' if p in usable else 'no access'})" for p in ports)
    if not denied:
        return Check(name, "ok", found)
    groups = set()
    for p in denied:
        with contextlib.suppress(OSError, KeyError):
            groups.add(grp.getgrgid(os.stat(p).st_gid).gr_name)
    group = ", ".join(sorted(groups)) or "dialout"
    fix = (
        f"sudo usermod -aG {group.split(', ')[0]} $USER, then log in again (ports of group {group})"
    )
    return Check(name, "missing", found, fix)


def check_module(name: str, module: str, fix: str, distribution: str | None = None) -> Check:
    """Whether ``module`` imports (really imported: a broken install fails here), and its
    version."""
    try:
        imported = __import__(module)
    except Exception as exc:
        return Check(
            name, "missing", f"{module} not importable ({type(exc).__name__}: {exc})"[:200], fix
        )
    version = getattr(imported, "__version__", None) or _version_of(distribution or module) or "?"
    return Check(name, "ok", f"{module} {version}")


def check_rerun() -> Check:
    """rerun-sdk's version against the project's pin (a viewer reads only its own minor version),
    and the viewer binary it ships."""
    name = "rerun (recordings, viewer)"
    try:
        import rerun
    except Exception as exc:
        return Check(
            name, "missing", f"not importable ({exc})", "pip install -e . (rerun-sdk==0.41.*)"
        )
    pin = next(
        (r.split(";")[0] for r in metadata.requires("ctrlbox") or [] if r.startswith("rerun-sdk")),
        "rerun-sdk",
    )
    from ctrlbox.recording import viewer_executable

    try:
        viewer = viewer_executable()
    except Exception as exc:
        viewer = f"no viewer binary ({exc})"
    found = f"{rerun.__version__} (project pins {pin}); viewer {viewer}"
    wanted = pin.partition("==")[2].rstrip(".*")
    if wanted and not rerun.__version__.startswith(wanted):
        return Check(
            name, "warning", found, f"pip install '{pin}': recordings need the pinned viewer"
        )
    if not Path(viewer).is_file():
        return Check(name, "missing", found, "pip install --force-reinstall 'rerun-sdk==0.41.*'")
    return Check(name, "ok", found)


def run_checks(
    env: Mapping[str, str] | None = None,
    cpuinfo: Path = CPUINFO,
    dev: Path = Path("/dev"),
) -> list[Check]:
    """Every check, in the report's order. ``env`` stands for the environment (``PATH``,
    ``VK_ICD_FILENAMES``, ``OMP_NUM_THREADS``); ``cpuinfo`` and ``dev`` for /proc/cpuinfo and
    /dev."""
    env = dict(os.environ if env is None else env)
    extra = {
        "learned": "pip install -e '.[learned]'",
        "analysis": "pip install -e '.[analysis]'",
    }
    return [
        check_cpu(cpuinfo),
        check_torch(env),
        check_bf16_matmul(),
        *plugin_checks(),
        check_vulkan(env),
        check_chromium(env),
        check_avr_gcc(env),
        check_simavr(env),
        check_serial(dev),
        check_module("ray (grid --engine ray)", "ray", extra["analysis"]),
        check_module("onnxruntime (-o runtime=onnx)", "onnxruntime", extra["learned"]),
        check_module(
            "mujoco (twin, inverted-pendulum)", "mujoco", "pip install -e . (mujoco==4.0.*)"
        ),
        check_module("matplotlib (replay --plot)", "matplotlib", extra["analysis"]),
        check_rerun(),
    ]


def version_line() -> str:
    """``ctrlbox X (python Y, torch Z, rerun-sdk W)``, from the installed metadata (no imports)."""
    parts = [f"python {platform.python_version()}"]
    for dist in ("torch", "rerun-sdk"):
        parts.append(f"{dist} {_version_of(dist) or 'not installed'}")
    return f"ctrlbox {_version_of('ctrlbox') or 'unknown'} ({', '.join(parts)})"


# ----------------------------------------------------------------------------------- the command
_STYLE = {"ok": "green", "warning": "yellow", "missing": "bold red"}


def print_report(checks: list[Check], console) -> None:
    from rich.markup import escape
    from rich.table import Table

    table = Table(title="ctrlbox doctor: what this machine can do")
    table.add_column("check")
    table.add_column("status")
    table.add_column("found")
    table.add_column("fix")
    for c in checks:
        status = f"[{_STYLE[c.status]}]{c.status}[/]"
        table.add_row(escape(c.name), status, escape(c.found), escape(c.fix))
    console.print(table)
    missing = [c.name for c in checks if c.status == "missing"]
    if missing:
        names = escape(", ".join(missing))
        console.print(f"missing: {len(missing)} of {len(checks)} ({names})", highlight=False)
    else:
        console.print(f"nothing missing ({len(checks)} checks)", highlight=False)


def doctor(
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the checks as JSON on the last line of stdout.")
    ] = False,
    strict: Annotated[
        bool, typer.Option(help="Exit 1 if anything is missing (warnings do not count).")
    ] = False,
) -> None:
    """Say what this machine can do (CPU and bf16, torch, Vulkan, Chromium, firmware tools, serial
    ports, optional packages) and what to install for the rest.

    Exits 0 whatever is missing (it is a report), unless --strict.
    Example: ctrlbox doctor
    """
    from ctrlbox.console import err_console, make_console

    checks = run_checks()
    print_report(checks, err_console if json_out else make_console())
    if json_out:
        payload = {
            "version": version_line(),
            "checks": [asdict(c) for c in checks],
            "missing": [c.name for c in checks if c.status == "missing"],
        }
        sys.stdout.write(json.dumps(payload) + "\n")
        sys.stdout.flush()
    if strict and any(c.status == "missing" for c in checks):
        raise typer.Exit(1)
