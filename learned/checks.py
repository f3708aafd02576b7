"""What ``ctrlbox doctor`` checks of the learned room (entry points of group ``ctrlbox.checks``)."""

from __future__ import annotations

import contextlib

from ctrlbox.doctor import Check


def check_precision() -> Check:
    """The training precision the project picks here: learned/train.py's DEFAULT_PRECISION, after
    its fall-back (``resolve_precision``: bf16 only on CUDA or a CPU with bf16 units)."""
    from ctrlbox.learned import train

    device = "cpu"
    with contextlib.suppress(Exception):
        device = train.resolve_device("auto")
    default = train.DEFAULT_PRECISION
    picked, note = train.resolve_precision(default, device)
    found = f"default {default}; here {picked} on {device}"
    if picked == default:
        return Check("training precision", "ok", found)
    return Check(
        "training precision", "warning", f"{found} ({note})",
        "none needed: --precision fp32 says so explicitly (bf16 needs AVX-512 bf16, AMX or CUDA)",
    )  # fmt: skip
