"""The report's figures (matplotlib, Agg, fixed sizes and fonts). Each function takes plain data
the report has read from result files, writes one PNG, and returns its path, or None when there
is nothing to draw (the report then says what is missing)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

COLOURS = {"dt": "tab:red", "dlstm": "tab:blue", "bc": "tab:green", "expert": "black"}
NAMES = {"dt": "DT", "dlstm": "DLSTM", "bc": "BC", "expert": "expert"}
CONTROL_PERIOD_MS = 4.0


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "figure.dpi": 110, "savefig.dpi": 110})
    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _label_axes(ax, title: str, ylabel: str, legend_size: int = 8) -> None:
    """A panel's title, the training-step axis, ``ylabel``, a light grid and the legend."""
    ax.set_title(title)
    ax.set_xlabel("training step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)


def learning_curves(panels: dict[str, dict[str, list[list[dict]]]], path: Path) -> Path | None:
    """panels: title -> model -> one learning curve per seed (rows with step, return_mean)."""
    panels = {t: m for t, m in panels.items() if any(m.values())}
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.0), squeeze=False)
    for ax, (title, models) in zip(axes[0], panels.items(), strict=True):
        for model, curves in models.items():
            for i, curve in enumerate(curves):
                steps = [r["step"] for r in curve]
                ret = [r["return_mean"] for r in curve]
                ax.plot(
                    steps,
                    ret,
                    "o-",
                    color=COLOURS[model],
                    alpha=0.7,
                    ms=3,
                    label=NAMES[model] if i == 0 else None,
                )
        _label_axes(ax, title, "return (30 episodes)")
    return _save(fig, path)


def budget_curves(
    panels: dict[str, dict[str, dict[str, list[list[dict]]]]], path: Path
) -> Path | None:
    """panels: title -> budget -> model -> one learning curve per seed (rows with step,
    return_mean). The first budget of a panel is drawn dashed (the shorter), the others solid;
    the step axis is logarithmic so that 6,000 and 120,000 steps both read."""
    panels = {t: b for t, b in panels.items() if any(c for m in b.values() for c in m.values())}
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    for ax, (title, budgets) in zip(axes[0], panels.items(), strict=True):
        for k, (budget, models) in enumerate(budgets.items()):
            style = "o--" if k == 0 else "o-"
            for model, curves in models.items():
                for i, curve in enumerate(curves):
                    ax.plot(
                        [r["step"] for r in curve],
                        [r["return_mean"] for r in curve],
                        style,
                        color=COLOURS[model],
                        alpha=0.4 if k == 0 else 0.8,
                        ms=3,
                        label=f"{NAMES[model]}, {budget}" if i == 0 else None,
                    )
        ax.set_xscale("log")
        _label_axes(ax, title, "return (30 episodes)")
    return _save(fig, path)


def noise_sweep(
    sigmas: list[float],
    paper: dict[str, list[list[float]]],
    release: dict[str, list[float | None]],
    ceiling: float,
    path: Path,
) -> Path | None:
    """Return against the expert data's action noise σ. paper: model -> per σ, the seeds' means;
    release: model -> per σ, seed 0's mean (None where missing)."""
    if not any(v for per in paper.values() for v in per):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    x = np.arange(len(sigmas))
    for k, (model, per_sigma) in enumerate(paper.items()):
        offset = (k - 1) * 0.08
        means = [np.mean(v) if v else np.nan for v in per_sigma]
        for xi, values in zip(x, per_sigma, strict=True):
            ax.plot(np.full(len(values), xi + offset), values, ".", color=COLOURS[model], alpha=0.6)
        ax.plot(
            x + offset, means, "-", color=COLOURS[model], label=f"{NAMES[model]} (mean of seeds)"
        )
        rel = [np.nan if v is None else v for v in release.get(model, [])]
        if rel and not all(np.isnan(rel)):
            ax.plot(
                x + offset,
                rel,
                "x--",
                color=COLOURS[model],
                alpha=0.6,
                label=f"{NAMES[model]} release, seed 0",
            )
    ax.axhline(ceiling, color="grey", lw=0.8, ls=":")
    ax.set_xticks(x, [f"{s:g}" for s in sigmas])
    ax.set_xlabel("action noise σ of the expert's data (V)")
    ax.set_ylabel("return (30 episodes)")
    ax.set_title("Furuta stabilization: what noise in the data does")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return _save(fig, path)


def loss_curves(
    panels: dict[str, dict[str, list[list[float]]]], block: int, path: Path
) -> Path | None:
    """panels: title -> label -> one loss trace per seed (means over ``block`` steps)."""
    panels = {t: m for t, m in panels.items() if any(m.values())}
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    styles = ["-", "--", ":", "-."]
    for ax, (title, series) in zip(axes[0], panels.items(), strict=True):
        for k, (label, traces) in enumerate(series.items()):
            colour = COLOURS["dlstm"] if label.startswith("DLSTM") else COLOURS["dt"]
            for i, trace in enumerate(traces):
                steps = (np.arange(len(trace)) + 1) * block
                ax.plot(
                    steps,
                    trace,
                    styles[k % 4],
                    color=colour,
                    alpha=0.7,
                    lw=1,
                    label=label if i == 0 else None,
                )
        ax.set_yscale("log")
        _label_axes(ax, title, "training loss (MSE, V²)", legend_size=7)
    return _save(fig, path)


def phase_portraits(rows: dict[str, dict[str, list[dict[str, Any]]]], path: Path) -> Path | None:
    """rows: data label -> panel label (a model, or "expert") -> episodes (alpha, alpha_dot)."""
    rows = {r: panels for r, panels in rows.items() if any(panels.values())}
    if not rows:
        return None
    plt = _plt()
    n_cols = max(len(p) for p in rows.values())
    fig, axes = plt.subplots(
        len(rows),
        n_cols,
        figsize=(2.9 * n_cols, 2.7 * len(rows)),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    for r, (row_label, panels) in enumerate(rows.items()):
        for c in range(n_cols):
            ax = axes[r][c]
            if c >= len(panels):
                ax.axis("off")
                continue
            label, episodes = list(panels.items())[c]
            model = label.split()[0].lower()
            if not episodes:  # a model the row names without a probe: say so, leave no gap
                ax.text(0.5, 0.5, "no probe yet", ha="center", va="center", transform=ax.transAxes)
            for ep in episodes:
                alpha = np.angle(np.exp(1j * (np.asarray(ep["alpha"]) - np.pi)))  # about upright
                alpha, alpha_dot = break_at_wraps(alpha, np.asarray(ep["alpha_dot"], dtype=float))
                ax.plot(alpha, alpha_dot, lw=0.7, color=COLOURS.get(model, "k"), alpha=0.8)
            ax.set_title(f"{label}\n{row_label}", fontsize=7)
            ax.grid(alpha=0.3)
            if r == len(rows) - 1:
                ax.set_xlabel("α − π (rad)")
            if c == 0:
                ax.set_ylabel("α̇ (rad/s)")
    return _save(fig, path)


def break_at_wraps(angle: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An angle wrapped to (−π, π] and its partner with NaN put between two samples where the
    angle jumps by more than π: the line then breaks at the wrap instead of drawing a bar across
    the panel from +π to −π."""
    angle = np.asarray(angle, dtype=float)
    other = np.asarray(other, dtype=float)
    jumps = np.flatnonzero(np.abs(np.diff(angle)) > np.pi) + 1
    return np.insert(angle, jumps, np.nan), np.insert(other, jumps, np.nan)


def seed_dots(
    panels: dict[str, dict[str, list[float]]], ceiling: float, title: str, path: Path
) -> Path | None:
    """panels: title -> label (a model and its options) -> the seeds' returns. A dot a seed, a
    bar the mean, so a contrast carried by one seed shows as one."""
    panels = {t: m for t, m in panels.items() if any(m.values())}
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.4 * len(panels) + 0.6, 3.2), squeeze=False, sharey=True
    )
    for ax, (panel, series) in zip(axes[0], panels.items(), strict=True):
        labels = list(series)
        for x, label in enumerate(labels):
            values = series[label]
            colour = COLOURS.get(label.split()[0].rstrip(",").lower(), "k")
            if values:
                ax.bar(x, np.mean(values), 0.6, color=colour, alpha=0.25)
                jitter = np.linspace(-0.12, 0.12, len(values)) if len(values) > 1 else [0.0]
                ax.plot(x + np.asarray(jitter), values, "o", color=colour, ms=4)
            else:
                ax.text(x, 0.2, "missing", ha="center", fontsize=7, rotation=90)
        ax.axhline(ceiling, color="grey", lw=0.8, ls=":")
        ax.set_xticks(range(len(labels)), [lb.replace(", ", "\n", 1) for lb in labels], fontsize=7)
        ax.set_title(panel, fontsize=8)
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].set_ylabel("return (30 episodes)")
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def rtg_influence(
    panels: dict[str, dict[str, list[list[tuple[float, float]]]]],
    data_return: dict[str, float],
    path: Path,
) -> Path | None:
    """panels: title -> model -> one list of (target return, evaluation return) points a seed."""
    panels = {t: m for t, m in panels.items() if any(m.values())}
    if not panels:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.8 * len(panels), 3.2), squeeze=False)
    for ax, (title, models) in zip(axes[0], panels.items(), strict=True):
        for model, curves in models.items():
            for i, points in enumerate(curves):
                points = sorted(points)
                ax.plot(
                    [p[0] for p in points],
                    [p[1] for p in points],
                    "o-",
                    color=COLOURS[model],
                    ms=3,
                    lw=1.2,
                    alpha=0.8,
                    label=f"{NAMES[model]} ({len(curves)} seed{'s' * (len(curves) > 1)})"
                    if i == 0
                    else None,
                )
        if title in data_return:
            ax.axvline(data_return[title], color="grey", ls=":", lw=1, label="data's mean return")
        # the whole return range, not a zoom on differences of 1e-4 (and return = target dotted)
        values = [p[1] for curves in models.values() for pts in curves for p in pts]
        targets = [p[0] for curves in models.values() for pts in curves for p in pts]
        lo, hi = min([*values, *targets, 0.0]), max([*values, *targets, 0.0])
        pad = 0.05 * (hi - lo or 1.0)
        ax.set_ylim(lo - pad, hi + pad)
        ax.plot([lo, hi], [lo, hi], color="grey", lw=0.6, ls="--", label="return = target")
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("target return (conditioning)")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def inference_time(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """rows: model, runtime, p50_ms, p99_ms."""
    if not rows:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 3.2))

    def label(row: dict[str, Any]) -> str:  # "dlstm streaming" -> "DLSTM\nstreaming\nonnx"
        first, *rest = row["model"].split()
        return "\n".join([NAMES.get(first, first), *rest, row["runtime"]])

    labels = [label(r) for r in rows]
    x = np.arange(len(rows))
    ax.bar(x - 0.18, [r["p50_ms"] for r in rows], 0.36, label="p50", color="tab:blue")
    ax.bar(x + 0.18, [r["p99_ms"] for r in rows], 0.36, label="p99", color="tab:orange")
    ax.axhline(CONTROL_PERIOD_MS, color="red", ls="--", lw=1, label="4 ms period (250 Hz)")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("time per control step (ms)")
    ax.set_title("per-step inference, batch 1, one thread")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    return _save(fig, path)
