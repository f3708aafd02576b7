"""`ctrlbox --version` and `ctrlbox doctor`: each check reports missing when its thing is made
absent (a PATH without the tools, a cpuinfo without bf16 flags, a Vulkan loader pointed at no
driver), the table and --json say the same, and --strict's exit code follows what is missing."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import pytest
from clitools import ctrlbox, ctrlbox_command

from ctrlbox import doctor

# What the report covers (issue 23): a row whose name holds each of these.
TOPICS = (
    "cpu", "torch", "bf16", "precision", "vulkan", "chromium", "avr-gcc", "simavr", "serial",
    "ray", "onnxruntime", "mujoco", "rerun",
)  # fmt: skip

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Test CPU 9000
flags\t\t: fpu vme sse sse2 avx2 {extra}

processor\t: 1
model name\t: Test CPU 9000
flags\t\t: fpu vme sse sse2 avx2 {extra}
"""


def test_version_prints_the_installed_version():
    p = ctrlbox("--version")
    assert p.returncode == 0, p.stderr
    line = p.stdout.strip()
    assert line.startswith(f"ctrlbox {importlib.metadata.version('ctrlbox')} (")
    assert f"python {platform.python_version()}" in line
    assert f"rerun-sdk {importlib.metadata.version('rerun-sdk')}" in line
    assert len(p.stdout.strip().splitlines()) == 1


# ------------------------------------------------------------------------------- single checks
def test_cpu_check_reads_bf16_units_from_cpuinfo(tmp_path):
    missing = doctor.check_cpu(tmp_path / "no-cpuinfo")
    assert missing.status == "missing" and "cannot read" in missing.found

    with_amx = tmp_path / "amx"
    with_amx.write_text(CPUINFO.format(extra="avx512f amx_bf16 amx_tile"))
    ok = doctor.check_cpu(with_amx)
    assert ok.status == "ok"
    assert "Test CPU 9000" in ok.found and "amx_bf16" in ok.found
    assert "avx512_bf16" not in ok.found  # only the flags it has

    without = tmp_path / "plain"
    without.write_text(CPUINFO.format(extra="avx512f"))  # AVX-512 without its bf16 extension
    plain = doctor.check_cpu(without)
    assert plain.status == "warning" and "no bf16 units" in plain.found
    assert "fp32" in plain.fix


def test_firmware_tools_and_chromium_are_missing_from_an_empty_path(tmp_path):
    env = {**os.environ, "PATH": str(tmp_path)}
    for check in (doctor.check_avr_gcc, doctor.check_simavr):
        result = check(env)
        assert result.status == "missing", result
        assert "make -s -C hw/firmware deps" in result.fix
    chromium = doctor.check_chromium(env)
    assert chromium.status == "missing" and chromium.found == "no Chromium on PATH"
    assert "make browser-deps" in chromium.fix


def test_a_fake_avr_gcc_on_path_is_found_with_its_version(tmp_path):
    fake = tmp_path / "avr-gcc"
    fake.write_text("#!/bin/sh\necho 'avr-gcc (Fake) 9.9.9'\n")
    fake.chmod(0o755)
    result = doctor.check_avr_gcc({**os.environ, "PATH": str(tmp_path)})
    assert result.status == "ok"
    assert "avr-gcc (Fake) 9.9.9" in result.found and str(fake) in result.found


def test_vulkan_is_missing_when_the_loader_is_pointed_at_no_driver(tmp_path):
    manifest = tmp_path / "missing_icd.json"
    env = {**os.environ, "VK_ICD_FILENAMES": str(manifest), "VK_DRIVER_FILES": str(manifest)}
    result = doctor.check_vulkan(env)
    assert result.status == "missing" and result.found
    assert "--plot" in result.fix  # the way out without a GPU


def test_serial_ports_are_listed_with_their_access(tmp_path):
    none = doctor.check_serial(tmp_path)
    assert none.status == "warning" and "ctrlbox emulate" in none.fix

    port = tmp_path / "ttyACM0"
    port.write_text("")
    (tmp_path / "serial" / "by-id").mkdir(parents=True)
    (tmp_path / "serial" / "by-id" / "usb-Arduino_Mega-if00").symlink_to(port)
    (tmp_path / "ttyS0").write_text("")  # a built-in UART: not a rig's USB port
    ok = doctor.check_serial(tmp_path)
    assert ok.status == "ok", ok
    assert f"{port} (rw)" in ok.found and "usb-Arduino_Mega-if00 (rw)" in ok.found
    assert "ttyS0" not in ok.found

    if os.geteuid() == 0:
        pytest.skip("root opens any device: the no-access case needs an ordinary user")
    port.chmod(0o000)
    denied = doctor.check_serial(tmp_path)
    assert denied.status == "missing" and "no access" in denied.found
    assert "usermod -aG" in denied.fix


def test_modules_are_really_imported():
    absent = doctor.check_module("x", "ctrlbox_no_such_module", "pip install it")
    assert absent.status == "missing" and absent.fix == "pip install it"
    numpy = doctor.check_module("numpy", "numpy", "pip install numpy")
    assert numpy.status == "ok" and importlib.metadata.version("numpy") in numpy.found


def test_torch_check_reports_its_threads_and_omp_num_threads():
    torch = pytest.importorskip("torch")
    result = doctor.check_torch({"OMP_NUM_THREADS": "3"})
    assert result.status == "ok"
    assert torch.__version__ in result.found
    assert f"{torch.get_num_threads()} threads" in result.found
    assert "OMP_NUM_THREADS=3" in result.found
    assert "unset" in doctor.check_torch({}).found


def test_bf16_autocast_matmul_runs_and_the_precision_follows_the_cpu_flags():
    pytest.importorskip("torch")
    matmul = doctor.check_bf16_matmul(size=64)
    assert matmul.status == "ok" and "bf16" in matmul.found and "fp32" in matmul.found
    from ctrlbox.learned.checks import check_precision

    precision = check_precision()
    # The project's rule, read independently: bf16 where /proc/cpuinfo shows AVX-512 bf16 or AMX.
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        flags = []
    fast = "avx512_bf16" in flags or "amx_bf16" in flags
    if fast:
        assert precision.status == "ok" and "here bf16" in precision.found
    else:
        assert precision.status == "warning" and "here fp32" in precision.found


def test_the_probes_are_time_bounded_and_leave_no_process_behind(tmp_path):
    pid_file = tmp_path / "helper.pid"
    hung = tmp_path / "chromium"
    # A "browser" that starts a helper and then hangs, as a broken Chromium does.
    hung.write_text(f"#!/bin/sh\nsleep 60 &\necho $! > {pid_file}\nsleep 60\n")
    hung.chmod(0o755)
    start = time.monotonic()
    started, why = doctor.chromium_starts(str(hung), timeout=1.0)
    assert not started and "within 1 s" in why
    assert time.monotonic() - start < 15
    helper = int(pid_file.read_text())
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(helper, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"the hung probe's helper {helper} outlived the timeout")


# ------------------------------------------------------------------------------- the command
def _stripped_env(tmp_path: Path) -> dict[str, str]:
    """No tools on PATH, the Vulkan loader pointed at a missing driver, a wide terminal."""
    manifest = tmp_path / "missing_icd.json"
    empty = tmp_path / "bin"
    empty.mkdir(exist_ok=True)
    return {
        **os.environ, "PATH": str(empty), "VK_ICD_FILENAMES": str(manifest),
        "VK_DRIVER_FILES": str(manifest), "COLUMNS": "250", "OMP_NUM_THREADS": "1",
    }  # fmt: skip


def _table_rows(text: str) -> dict[str, str]:
    """check name -> status of a rich table (a row's continuation lines have no name)."""
    rows = {}
    for line in text.splitlines():
        if not line.startswith("│"):
            continue
        cells = [c.strip() for c in line.strip("│").split("│")]
        if len(cells) == 4 and cells[0] and cells[1]:
            rows[cells[0]] = cells[1]
    return rows


@pytest.fixture(scope="module")
def stripped_run(tmp_path_factory) -> subprocess.CompletedProcess:
    env = _stripped_env(tmp_path_factory.mktemp("doctor"))
    return subprocess.run(
        ctrlbox_command("doctor", "--json", "--strict"),
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip


def test_json_agrees_with_the_table_and_strict_fails_on_what_is_missing(stripped_run):
    p = stripped_run
    assert "Traceback" not in p.stderr, p.stderr
    assert p.returncode == 1, p.stderr  # --strict, and chromium, avr-gcc, vulkan are missing
    report = json.loads(p.stdout.strip().splitlines()[-1])
    checks = {c["name"]: c for c in report["checks"]}
    table = _table_rows(p.stderr)  # with --json the table goes to stderr
    assert table == {name: c["status"] for name, c in checks.items()}
    for topic in TOPICS:
        assert any(topic in name for name in checks), f"no check about {topic}"
    for c in checks.values():
        assert c["status"] in doctor.STATUSES and c["found"]
        if c["status"] == "missing":
            assert c["fix"], f"{c['name']} is missing without a fix"
    status = {topic: next(c for n, c in checks.items() if topic in n)["status"] for topic in TOPICS}
    for gone in ("vulkan", "chromium", "avr-gcc", "simavr"):
        assert status[gone] == "missing"
    assert report["missing"] == [n for n, c in checks.items() if c["status"] == "missing"]
    assert report["version"].startswith(f"ctrlbox {importlib.metadata.version('ctrlbox')}")


def test_doctor_is_a_report_exit_0_with_parts_missing(tmp_path):
    p = subprocess.run(
        ctrlbox_command("doctor"), capture_output=True, text=True, env=_stripped_env(tmp_path),
        timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    rows = _table_rows(p.stdout)
    assert len(rows) >= len(TOPICS)
    assert rows[next(n for n in rows if "chromium" in n)] == "missing"
    assert "missing:" in p.stdout


@pytest.mark.parametrize(
    ("statuses", "code"),
    [(("ok", "ok"), 0), (("ok", "warning"), 0), (("warning", "missing"), 1)],
)
def test_strict_exit_code_counts_missing_only(monkeypatch, statuses, code):
    from typer.testing import CliRunner

    from ctrlbox.cli import app

    checks = [doctor.Check(f"check {i}", s, "found", "fix") for i, s in enumerate(statuses)]
    monkeypatch.setattr(doctor, "run_checks", lambda: checks)
    result = CliRunner().invoke(app, ["doctor", "--strict"])
    assert result.exit_code == code, result.output
    plain = CliRunner().invoke(app, ["doctor"])
    assert plain.exit_code == 0, plain.output


def test_a_check_status_outside_the_three_is_refused():
    with pytest.raises(ValueError, match="status must be one of ok, warning, missing"):
        doctor.Check("x", "fine", "found")


def test_the_doctor_module_imports_no_plugin_package():
    code = (
        "import sys, ctrlbox.doctor, ctrlbox.cli; "
        "bad = [m for m in sys.modules if m.split('.')[:2] in "
        "(['ctrlbox', 'hw'], ['ctrlbox', 'learned'], ['ctrlbox', 'analysis'])]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
