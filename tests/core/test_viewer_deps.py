"""The viewer tests' guards try the real thing: a Vulkan driver that makes an instance with a
device, a Chromium that renders a page. A guard that cannot say no would run those tests where
they must fail (a file-existence check once did)."""

from __future__ import annotations

import os

import viewer_deps


def test_the_vulkan_guard_says_no_when_the_loader_finds_no_driver(tmp_path):
    manifest = tmp_path / "missing_icd.json"  # the loader reads only the ICDs named here
    env = {**os.environ, "VK_ICD_FILENAMES": str(manifest), "VK_DRIVER_FILES": str(manifest)}
    found, why = viewer_deps.vulkan_device(env)
    assert not found
    assert why  # says what it found, for the skip's line


def test_the_chromium_guard_says_no_for_a_binary_that_does_not_render(tmp_path):
    assert viewer_deps.chromium_starts(None) == (False, "no Chromium on PATH")
    # A "browser" that starts and exits 0 without rendering must not pass.
    fake = tmp_path / "chromium"
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(0o755)
    started, why = viewer_deps.chromium_starts(str(fake))
    assert not started and "did not render" in why
    # A binary that cannot be executed at all.
    broken = tmp_path / "broken"
    broken.write_text("not a program")
    broken.chmod(0o644)
    assert viewer_deps.chromium_starts(str(broken))[0] is False
