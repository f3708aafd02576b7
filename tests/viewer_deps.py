"""Whether this machine can run the viewer tests: a Vulkan driver that loads and shows a device,
a Chromium that starts headless. The probes are `ctrlbox doctor`'s (ctrlbox/doctor.py), so a skip
here and the doctor's report answer from the same check; each runs in a child process (a broken
driver may crash the process that loads it) under a time limit, and answers with a reason, so a
skip says what was found.

A guard that only looked for files (an ICD manifest, a binary on PATH) would let the tests run
where the driver or browser cannot start; these try the real thing, as the tests will.
"""

from __future__ import annotations

import functools

from ctrlbox.doctor import HINT, chromium_binary, chromium_starts, vulkan_device

__all__ = ["HINT", "chromium", "chromium_binary", "chromium_starts", "vulkan", "vulkan_device"]


@functools.cache
def vulkan() -> tuple[bool, str]:
    """(found, why) of a Vulkan instance with a device, probed once per test session."""
    return vulkan_device()


@functools.cache
def chromium() -> tuple[bool, str]:
    """(started, why) of headless Chromium rendering a page, probed once per test session."""
    return chromium_starts(chromium_binary())
