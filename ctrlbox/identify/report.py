"""What ``ctrlbox identify`` writes: the preset file, the fit's plot and its report.

- ``rig.toml``: every field of :class:`~ctrlbox.model.FurutaParams` (``--params rig.toml`` reads
  it back), each estimated one with its 95 % interval as a comment;
- ``rig-fit.png``: per segment, the measured angles against the fitted model's, and the
  residuals;
- ``rig-fit.md``: the estimates with their intervals, the correlation matrix, the Fisher
  information's condition number and least-excited direction, the residuals, and the held-out
  scores when ``--validate`` ran.

Each is written atomically (:mod:`ctrlbox.atomic`), after the fit, so a refused input writes
nothing.
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctrlbox.identify.fit import CORRELATED, RESTART_SHARE, UNITS, Fit
from ctrlbox.identify.validate import Score

# What a restarted fit (Fit.restarted) says, in the summary and in rig-fit.md.
RESTART_NOTE = (
    f"the first start stalled, so the fit was restarted from a fit of the first "
    f"{RESTART_SHARE:.0%} of each segment"
)
POORLY = 0.5  # a relative standard deviation above this: the data do not pin the parameter
MAX_PLOTTED = 4  # segments drawn in the figure


def report_paths(out: Path) -> tuple[Path, Path]:
    """The plot and the report next to ``out``: ``rig.toml`` → ``rig-fit.png``, ``rig-fit.md``."""
    stem = out.with_suffix("")
    return stem.with_name(stem.name + "-fit.png"), stem.with_name(stem.name + "-fit.md")


def relative_std(fit: Fit) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(fit.estimate != 0, fit.std / np.abs(fit.estimate), np.inf)


def correlated(fit: Fit) -> bool:
    """Whether the residuals are far from white noise (their intervals then too narrow)."""
    return max(abs(v) for v in fit.lag1) > CORRELATED


def poorly_identified(fit: Fit) -> list[str]:
    """Estimated fields whose relative standard deviation exceeds :data:`POORLY` (a friction
    estimated at 0 excepted: its interval from 0 says it all)."""
    rel = relative_std(fit)
    return [n for n, r in zip(fit.names, rel, strict=True) if r > POORLY and n not in fit.at_bound]


def weakest_direction(fit: Fit, terms: int = 3) -> str:
    """The least-excited direction as its largest components (``+0.71 Lp −0.70 Jp``)."""
    v = fit.weakest
    if not np.all(np.isfinite(v)):
        return "undetermined"
    order = np.argsort(-np.abs(v))[:terms]
    return " ".join(f"{v[i]:+.2f} {fit.names[i]}" for i in order)


def preset_text(fit: Fit, sources: Sequence[str]) -> str:
    """The identified parameters as a TOML preset, intervals and provenance as comments."""
    estimated = dict(zip(fit.names, range(len(fit.names)), strict=True))
    rows = [
        "# ctrlbox identify: FurutaParams fitted to " + ", ".join(sources),
        f"# {sum(s.samples for s in fit.segments)} samples in {len(fit.segments)} segment(s); "
        f"angle residuals σ = {fit.sigma * 1e3:.3g} mrad; Fisher condition number "
        f"{fit.fisher_condition:.3g}",
        "# Estimated fields: value, then its 95 % interval (normal approximation, white noise",
        "# assumed). Fixed fields are the base preset's or --fix's; the data fix only products",
        "# with Mp (the scale), so Mp, g and Rm are held.",
        f"# residuals' lag-1 autocorrelation: θ {fit.lag1[0]:.2f}, α {fit.lag1[1]:.2f}"
        + (" (not white noise: the intervals are too narrow)" if correlated(fit) else ""),
    ]
    if fit.delay:
        rows.append(f"# input delay: {fit.delay} sample(s)")
    for f in dataclasses.fields(fit.params):
        value = getattr(fit.params, f.name)
        line = f"{f.name} = {value!r}"
        if f.name in estimated:
            lo, hi = fit.interval(f.name)
            rel = relative_std(fit)[estimated[f.name]]
            note = f"  # estimated, 95 %: [{lo:.4g}, {hi:.4g}] {UNITS.get(f.name, '')}"
            if f.name in fit.at_bound:
                note += " (at its bound)"
            elif rel > POORLY:
                note += " (poorly identified)"
            line += note
        elif f.name in fit.fixed:
            line += "  # fixed"
        rows.append(line)
    return "\n".join(rows) + "\n"


def figure_png(fit: Fit) -> bytes:
    """Measured against fitted angles and the residuals, per segment (PNG bytes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = list(zip(fit.segments, fit.fitted, strict=True))[:MAX_PLOTTED]
    fig, axes = plt.subplots(
        3, len(shown), figsize=(5.5 * len(shown), 7.5), squeeze=False, sharex="col"
    )
    for col, (segment, traj) in enumerate(shown):
        t = np.arange(segment.samples) * segment.dt
        measured = np.column_stack([segment.theta, segment.alpha])
        for row, (label, j) in enumerate((("θ (rad)", 0), ("α (rad)", 1))):
            ax = axes[row, col]
            ax.plot(t, measured[:, j], ".", ms=1.5, color="0.35", label="measured")
            ax.plot(t, traj[:, j], lw=1.0, color="C3", label="identified model")
            ax.set_ylabel(label)
            if row == 0:
                ax.set_title(segment.source, fontsize=9)
                ax.legend(loc="upper right", fontsize=8)
        ax = axes[2, col]
        for j, name in enumerate(("θ", "α")):
            ax.plot(t, (measured[:, j] - traj[:, j]) * 1e3, lw=0.6, label=f"{name} residual")
        ax.set_ylabel("residual (mrad)")
        ax.set_xlabel("time (s)")
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(
        "ctrlbox identify: measured angles and the identified model\n"
        f"(multiple shooting, every {fit.segments[0].dt * 1e3:g} ms sample; residuals "
        f"σ = {fit.sigma * 1e3:.3g} mrad)",
        fontsize=10,
    )
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()


def score_rows(
    scores: Sequence[tuple[Score, Score]],
) -> list[tuple[str, str, str, str, str, str, str, str]]:
    """(log, angle, fit % identified, nominal, 1-step identified, nominal, 0.2 s ...) rows."""

    def pct(v: float) -> str:
        return "diverged" if not np.isfinite(v) else f"{v:.1f}"

    rows = []
    for ident, nominal in scores:
        for j, angle in enumerate(("θ", "α")):
            rows.append(
                (
                    ident.source + (" (upright)" if ident.upright else ""),
                    angle,
                    pct(ident.fit_percent[j]),
                    pct(nominal.fit_percent[j]),
                    f"{ident.one_step[j] * 1e3:.3g}",
                    f"{nominal.one_step[j] * 1e3:.3g}",
                    f"{ident.horizon[j] * 1e3:.3g}",
                    f"{nominal.horizon[j] * 1e3:.3g}",
                )
            )
    return rows


# Errors in mrad; "ident." the identified model, "nominal" the --base one.
SCORE_HEADER = (
    "log",
    "angle",
    "fit % ident.",
    "fit % nominal",
    "1-step ident.",
    "1-step nominal",
    "0.2 s ident.",
    "0.2 s nominal",
)


def report_text(
    fit: Fit | None, sources: Sequence[str], scores: Sequence[tuple[Score, Score]] = ()
) -> str:
    """The report as Markdown."""
    out = ["# ctrlbox identify", ""]
    if fit is not None:
        out += [
            f"Fitted to {', '.join(sources)}: {len(fit.segments)} segment(s), "
            f"{sum(s.samples for s in fit.segments)} samples; the fit "
            f"{'converged' if fit.success else 'did NOT converge'} in {fit.iterations} "
            f"iterations ({fit.seconds:.0f} s{'; ' + RESTART_NOTE if fit.restarted else ''}). "
            f"Angle residuals σ = {fit.sigma * 1e3:.3g} mrad, "
            f"lag-1 autocorrelation θ {fit.lag1[0]:.2f}, α {fit.lag1[1]:.2f}"
            + (
                " (not white noise: the model misses something, and the intervals, which assume "
                "white noise, are too narrow)."
                if correlated(fit)
                else " (white noise, as the intervals assume)."
            ),
            "",
            "| parameter | estimate | 95 % interval | rel. std | unit |",
            "|---|---|---|---|---|",
        ]
        rel = relative_std(fit)
        for i, name in enumerate(fit.names):
            lo, hi = fit.interval(name)
            out.append(
                f"| {name} | {fit.estimate[i]:.5g} | [{lo:.4g}, {hi:.4g}] | {rel[i]:.2%} | "
                f"{UNITS.get(name, '')} |"
            )
        fixed = ", ".join(f"{k} = {v:g}" for k, v in fit.fixed.items())
        out += ["", f"Held fixed: {fixed}.", ""]
        if fit.offsets is not None and fit.offset_std is not None:
            offsets = ", ".join(
                f"{s.source}: {o * 1e3:.3g} ± {1.96 * e * 1e3:.2g} mrad"
                for s, o, e in zip(fit.segments, fit.offsets, fit.offset_std, strict=True)
            )
            out += [f"α offsets (95 %): {offsets}.", ""]
        out += [
            f"Fisher information condition number (relative units): {fit.fisher_condition:.3g}; "
            f"least-excited direction: {weakest_direction(fit)}.",
            "",
        ]
        poor = poorly_identified(fit)
        if poor:
            out += [
                f"Poorly identified (relative std > {POORLY:.0%}): {', '.join(poor)}: excite "
                "longer or harder, or fix them (--fix NAME=VALUE).",
                "",
            ]
        out += ["Correlation matrix:", "", "| | " + " | ".join(fit.names) + " |"]
        out.append("|---" * (len(fit.names) + 1) + "|")
        for i, name in enumerate(fit.names):
            cells = " | ".join(f"{c:+.2f}" for c in fit.correlation[i])
            out.append(f"| {name} | {cells} |")
        out += ["", "Residual RMS per segment (mrad):", "", "| segment | θ | α |", "|---|---|---|"]
        for s, (e_theta, e_alpha) in zip(fit.segments, fit.rms, strict=True):
            out.append(f"| {s.source} | {e_theta * 1e3:.3g} | {e_alpha * 1e3:.3g} |")
        out.append("")
    if scores:
        out += [
            "## Held-out logs",
            "",
            "Free-run fit % (100 perfect, 0 the mean's), one-step and 0.2 s prediction errors "
            "(RMS, mrad, from a state fitted to the 0.2 s before); ident. is the identified "
            "model, nominal the --base one.",
            "",
            "| " + " | ".join(SCORE_HEADER) + " |",
            "|---" * len(SCORE_HEADER) + "|",
        ]
        out += ["| " + " | ".join(row) + " |" for row in score_rows(scores)]
        out.append("")
    return "\n".join(out)


def summary(fit: Fit | None, scores: Sequence[tuple[Score, Score]] = ()) -> dict[str, Any]:
    """The numbers as a flat dict (``--json``)."""
    data: dict[str, Any] = {}
    if fit is not None:
        data["estimates"] = {
            n: {"value": float(v), "std": float(s), "interval_95": list(fit.interval(n))}
            for n, v, s in zip(fit.names, fit.estimate, fit.std, strict=True)
        }
        data["fixed"] = fit.fixed
        data["sigma_rad"] = fit.sigma
        data["residual_lag1"] = list(fit.lag1)
        data["fisher_condition"] = fit.fisher_condition
        data["correlation"] = np.round(fit.correlation, 6).tolist()
        data["converged"] = fit.success
        data["iterations"] = fit.iterations
        data["restarted"] = fit.restarted
        data["poorly_identified"] = poorly_identified(fit)
        data["at_bound"] = fit.at_bound
    if scores:
        data["validation"] = [
            {
                "log": ident.source,
                "upright": ident.upright,
                "fit_percent": {"identified": ident.fit_percent, "nominal": nominal.fit_percent},
                "one_step_rad": {"identified": ident.one_step, "nominal": nominal.one_step},
                "horizon_rad": {"identified": ident.horizon, "nominal": nominal.horizon},
            }
            for ident, nominal in scores
        ]
    return data
