"""Whether this machine can run the viewer tests: a Vulkan driver that loads and shows a device,
a Chromium that starts headless. Each probe runs in a child process (a broken driver may crash
the process that loads it) and answers with a reason, so a skip says what was found.

A guard that only looked for files (an ICD manifest, a binary on PATH) would let the tests run
where the driver or browser cannot start; these try the real thing, as the tests will.
"""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys

# vkCreateInstance with an empty VkInstanceCreateInfo, then vkEnumeratePhysicalDevices: prints
# the number of devices (0 when the loader finds no ICD, or no ICD has a device).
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
vk.vkDestroyInstance(instance, None)
print(count.value if rc == 0 else 0)
"""

HINT = "make browser-deps (Debian: mesa-vulkan-drivers libvulkan1 chromium)"


def vulkan_device(env: dict[str, str] | None = None) -> tuple[bool, str]:
    """(True, "N devices") when a Vulkan instance can be made and sees a device."""
    try:
        p = subprocess.run(
            [sys.executable, "-c", _VULKAN_PROBE],
            capture_output=True,
            text=True,
            timeout=60,
            env=env,
        )
    except subprocess.TimeoutExpired:
        return False, "the Vulkan probe hung for 60 s"
    out = p.stdout.strip()
    if p.returncode == 0 and out.isdigit() and int(out) > 0:
        return True, f"{out} Vulkan device(s)"
    if p.returncode == 0:
        return False, "a Vulkan loader but no device (no driver: mesa-vulkan-drivers)"
    return False, out or f"the Vulkan probe failed (rc {p.returncode}): {p.stderr.strip()[-200:]}"


@functools.cache
def vulkan() -> tuple[bool, str]:
    return vulkan_device()


def chromium_binary() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def chromium_starts(binary: str | None) -> tuple[bool, str]:
    """(True, version) when headless Chromium starts and renders a page to its DOM."""
    if binary is None:
        return False, "no Chromium on PATH"
    cmd = [binary, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"]
    try:
        p = subprocess.run(
            [*cmd, "--dump-dom", "data:text/html,<p id=probe>ctrlbox-probe</p>"],
            capture_output=True,
            text=True,
            timeout=90,
        )
    except (subprocess.TimeoutExpired, OSError) as exc:
        return False, f"{binary} did not start headless: {exc}"
    if p.returncode == 0 and "ctrlbox-probe" in p.stdout:
        return True, binary
    return False, f"{binary} did not render a page (rc {p.returncode}): {p.stderr.strip()[-200:]}"


@functools.cache
def chromium() -> tuple[bool, str]:
    return chromium_starts(chromium_binary())
