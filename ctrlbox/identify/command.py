"""``ctrlbox identify``: fit the plant model to a rig's logs, and score it on held-out ones."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from ctrlbox.console import JsonSummary, err_console, fail, make_console, progress_bar


def _finite(value: Any) -> Any:
    """JSON without Infinity/NaN: non-finite numbers become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def identify(
    logs: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Logs to fit: .rrd recordings (ctrlbox excite --record) or .tlog files of "
            "--target hw; several at once.",
            show_default=False,
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="The identified preset (.toml); rig-fit.png and rig-fit.md are written beside it.",
        ),
    ] = None,
    base: Annotated[
        str,
        typer.Option(
            help="First guess, source of every fixed field, and the nominal model --validate "
            "compares with: a preset (paper, quanser) or a .toml file."
        ),
    ] = "paper",
    fix: Annotated[
        list[str] | None,
        typer.Option(
            "--fix",
            help="Hold a field at a measured value, NAME=VALUE (repeatable), e.g. --fix Lp=0.129; "
            "Mp, g and Rm are always held (at --base's values unless fixed here).",
        ),
    ] = None,
    delay: Annotated[
        int, typer.Option(min=0, max=100, help="Input delay, samples (the motor acts late).")
    ] = 0,
    offsets: Annotated[
        bool,
        typer.Option(
            "--offsets", help="Also estimate each log's α offset (encoder zeroed off hanging)."
        ),
    ] = False,
    validate: Annotated[
        list[Path] | None,
        typer.Option(
            "--validate",
            help="Held-out log to score the model on (repeatable): free-run fit %, one-step and "
            "0.2 s prediction errors, against --base.",
        ),
    ] = None,
    params: Annotated[
        str | None,
        typer.Option(help="The model --validate scores without fitting (e.g. rig.toml)."),
    ] = None,
    max_iter: Annotated[
        int, typer.Option(min=1, max=10000, help="Iteration limit (ipopt's, then Gauss-Newton's).")
    ] = 200,
    json_out: JsonSummary = False,
) -> None:
    """Fit the plant model's parameters to a rig's logs (grey-box, from the encoder angles).

    Multiple shooting in CasADi (ipopt, then Gauss-Newton); prints the estimates with 95 %
    intervals and writes them as a preset every command's --params reads. Held-out logs
    (--validate) score the identified model against the nominal one.

    Example: ctrlbox identify excite.rrd --out rig.toml --validate held-out.rrd
    """
    from rich.table import Table

    from ctrlbox.identify.fit import fit as run_fit
    from ctrlbox.identify.fit import parse_fix
    from ctrlbox.identify.logs import read_logs
    from ctrlbox.identify.report import (
        RESTART_NOTE,
        SCORE_HEADER,
        correlated,
        figure_png,
        poorly_identified,
        preset_text,
        relative_std,
        report_paths,
        report_text,
        score_rows,
        summary,
        weakest_direction,
    )
    from ctrlbox.identify.validate import score
    from ctrlbox.model import FurutaParams

    logs = logs or []
    held_out = validate or []
    if not logs and not held_out:
        fail("nothing to do: ctrlbox identify LOG... --out rig.toml (and/or --validate LOG)")
    if logs and out is None:
        fail("--out is needed to fit: where to write the identified preset (e.g. --out rig.toml)")
    if out is not None and out.suffix != ".toml":
        fail(f"--out needs a .toml path (the preset --params reads), got {out}")
    if out is not None and not logs:
        fail("--out needs logs to fit: ctrlbox identify LOG... --out rig.toml")
    if held_out and not logs and params is None:
        fail("--validate without logs to fit needs the model to score: --params rig.toml")
    if logs and params is not None:
        fail("--params names a model to validate; with logs to fit, the fit is that model")
    try:
        nominal = FurutaParams.preset(base)
        fixed = parse_fix(fix)
        segments = read_logs(logs) if logs else []
        validation = read_logs(held_out) if held_out else []
        model = FurutaParams.preset(params) if params is not None else None
        if segments and validation and not math.isclose(validation[0].dt, segments[0].dt):
            fail("the --validate logs have another sampling period than the fitted ones")
    except ValueError as exc:
        fail(str(exc))

    console = make_console(stderr=json_out)
    result = None
    sources = [p.name for p in logs]
    if segments:
        try:
            with progress_bar("fit iterations", max_iter, fields={"cost": ".4g"}) as update:
                result = run_fit(
                    segments,
                    nominal,
                    fixed,
                    delay=delay,
                    offsets=offsets,
                    max_iter=max_iter,
                    on_iteration=lambda i, cost: update(i, cost=cost),
                )
        except ValueError as exc:
            fail(str(exc))
        if not result.success:
            # Short of the budget the solvers stopped where they could not improve, from the
            # first guess and from the restart (fit.fit): more iterations would not help.
            more = "give it more (--max-iter), " if result.iterations >= max_iter else ""
            fail(
                f"the fit did not converge ({result.iterations} of {max_iter} iterations): "
                f"nothing written; {more}try a log with more excitation, a --base preset "
                "nearer the rig, or fix fields you measured (--fix NAME=VALUE)",
                code=1,
            )
        model = result.params
        table = Table(title=f"identified from {', '.join(sources)}")
        for column in ("parameter", "estimate", "95 % interval", "rel. std", "base"):
            table.add_column(column, justify="left" if column == "parameter" else "right")
        rel = relative_std(result)
        for i, name in enumerate(result.names):
            lo, hi = result.interval(name)
            table.add_row(
                name,
                f"{result.estimate[i]:.5g}",
                f"[{lo:.4g}, {hi:.4g}]",
                f"{rel[i]:.1%}",
                f"{getattr(nominal, name):.4g}",
            )
        console.print(table)
        console.print(
            f"residuals σ = {result.sigma * 1e3:.3g} mrad; Fisher condition number "
            f"{result.fisher_condition:.3g}; least-excited direction {weakest_direction(result)}",
            highlight=False,
        )
        if result.restarted:
            console.print(f"note: {RESTART_NOTE}", highlight=False)
        if correlated(result):
            err_console.print(
                f"[yellow]warning:[/] the residuals are not white noise (lag-1 autocorrelation "
                f"θ {result.lag1[0]:.2f}, α {result.lag1[1]:.2f}): the model misses something "
                f"(a delay: --delay; an offset: --offsets; a friction) and the intervals, "
                f"which assume white noise, are too narrow",
                highlight=False,
            )
        poor = poorly_identified(result)
        if poor:
            err_console.print(
                f"[yellow]warning:[/] poorly identified (relative std > 50 %): "
                f"{', '.join(poor)}; excite longer or harder, or --fix them",
                highlight=False,
            )

    scores = []
    if validation:
        assert model is not None
        with progress_bar("held-out logs", len(validation)) as update:
            for k, segment in enumerate(validation):
                scores.append((score(model, segment, delay), score(nominal, segment, delay)))
                update(k + 1)
        table = Table(title="held-out logs: identified against nominal (--base); errors RMS, mrad")
        for column in SCORE_HEADER:
            table.add_column(column, justify="left" if column in ("log", "angle") else "right")
        for row in score_rows(scores):
            table.add_row(*row)
        console.print(table)

    if result is not None and out is not None:
        from ctrlbox.atomic import write_bytes

        png, md = report_paths(out)
        try:
            figure = figure_png(result)
            write_bytes(md, report_text(result, sources, scores).encode())
            write_bytes(png, figure)
            write_bytes(out, preset_text(result, sources).encode())
        except OSError as exc:
            fail(f"cannot write {out}: {exc}", code=1)
        console.print(f"wrote {out} (use it: --params {out}), {png} and {md}", highlight=False)
    if json_out:
        sys.stdout.write(json.dumps(_finite(summary(result, scores))) + "\n")
        sys.stdout.flush()
