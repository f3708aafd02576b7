"""System identification, end to end, on three emulated rigs (issue 19's acceptance).

``make acceptance-identify`` (about ten minutes on two cores). For each rig, whose true
parameters differ from the ``paper`` preset: ``ctrlbox excite`` in simulation (encoders with
``--sensor-model --sensor-noise 0.5``) and through ``ctrlbox emulate --params`` on ``--target
hw`` (its ``.tlog``); ``ctrlbox identify`` on each log, with a held-out multisine log scored by
``--validate``; then an LQR designed on the identified preset and one designed on ``paper``,
each on the true rig for 30 episodes (``run --params ... --plant truth.toml``). Prints the
tables and writes them, with every number, to ``OUT/identify-acceptance.json`` (OUT defaults to
``runs/identify-acceptance``).

``--coverage N [--rig NAME]`` (``make identify-coverage``) measures instead how often the 95 %
intervals cover the truth: N simulated excitations of one rig (the same PRBS, sensor noise
drawn by ``--seed`` 1..N), each identified, then per parameter the share of intervals that
cover and the spread of ``z = (estimate - truth) / std`` (1 when the intervals are right).
Resumable (one JSON per seed under ``OUT/coverage-RIG``); about a minute a seed per core.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ctrlbox.identify.fit import ESTIMATED
from ctrlbox.model import FurutaParams

BIN = Path(sys.executable).parent
# The fitted excitation (on sim and on hw) and the simulated encoders, one place for every run.
PRBS = ("excite", "--signal", "prbs", "--amplitude", "1.5", "--duration", "20")
NOISY = ("--params", "truth.toml", "--sensor-model", "--sensor-noise", "0.5")
OUT = Path(os.environ.get("OUT", "runs/identify-acceptance"))
RIGS = {
    # a heavier and longer pendulum (its mass weighed: --fix Mp)
    "heavy-pendulum": ({"Mp": 0.060, "Lp": 0.200}, ["--fix", "Mp=0.060"]),
    # more viscous and Coulomb friction on both joints
    "friction": ({"Dr": 0.0015, "Dp": 5e-5, "Cr": 0.003, "Cp": 0.0002}, []),
    # a weaker motor (same winding resistance), a little more arm damping
    "weak-motor": ({"km": 0.028, "Dr": 0.0005}, []),
}


def ctrlbox(*args: str, cwd: Path) -> dict:
    """Run a ctrlbox command with --json; its JSON line."""
    done = subprocess.run(
        [str(BIN / "ctrlbox"), *args, "--json"], cwd=cwd, capture_output=True, text=True
    )
    if done.returncode:
        raise SystemExit(f"ctrlbox {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def hw_excite(folder: Path, truth: str) -> Path:
    """Excite the emulated rig (``emulate --params truth``) through --target hw; its .tlog."""
    link = (folder / "rig").resolve()  # the emulator runs in `folder`: a path from anywhere
    (folder / "hw.tlog").unlink(missing_ok=True)  # one log per run: the hw target keeps old ones
    emulator = subprocess.Popen(
        [str(BIN / "ctrlbox"), "emulate", "--link", str(link), "--params", truth],
        cwd=folder,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        ready, _, _ = select.select([emulator.stdout], [], [], 30)
        if not ready or not emulator.stdout.readline().startswith("listening on"):
            emulator.terminate()
            why = emulator.communicate(timeout=10)[1].strip().splitlines()
            raise SystemExit(f"the emulator did not start: {why[-1] if why else 'no output'}")
        ctrlbox(*PRBS, "--target", "hw", "--port", str(link), "--tlog", "hw.tlog", cwd=folder)
    finally:
        emulator.terminate()
        emulator.wait(timeout=10)
    return folder / "hw.tlog"


def truth_of(name: str) -> FurutaParams:
    """The rig's true parameters: the paper's preset with the rig's changes."""
    changes = RIGS[name][0]
    truth = FurutaParams().replace(**changes)
    # Jp follows a changed pendulum (a thin rod), as FurutaParams derives it.
    if "Mp" in changes or "Lp" in changes:
        truth = truth.replace(Jp=truth.Mp * truth.Lp**2 / 12.0)
    return truth


def z_scores(fit: dict, truth: dict) -> dict:
    """Per parameter: z = (estimate - truth) / std, and whether the 95 % interval covers."""
    rows = {}
    for p, est in fit["estimates"].items():
        lo, hi = est["interval_95"]
        rows[p] = {
            "estimate": est["value"],
            "truth": truth[p],
            "rel_error": (est["value"] - truth[p]) / truth[p] if truth[p] else None,
            "covered": lo <= truth[p] <= hi,
            "z": (est["value"] - truth[p]) / est["std"] if est["std"] else None,
        }
    return rows


def coverage(name: str, seeds: int, workers: int) -> None:
    """The intervals' coverage over ``seeds`` independent noisy excitations of rig ``name``."""
    folder = OUT / f"coverage-{name}"
    folder.mkdir(parents=True, exist_ok=True)
    truth = truth_of(name)
    (folder / "truth.toml").write_text(truth.to_toml())
    true = {n: getattr(truth, n) for n in ESTIMATED}

    def one(seed: int) -> dict:
        done = folder / f"seed{seed}.json"
        if done.is_file():
            return json.loads(done.read_text())
        log = f"seed{seed}.rrd"
        ctrlbox(*PRBS, *NOISY, "--seed", str(seed), "--record", log, cwd=folder)
        try:
            fit = ctrlbox("identify", log, "--out", f"seed{seed}.toml", *RIGS[name][1], cwd=folder)
            rows = z_scores(fit, true)
        except SystemExit as exc:  # a fit that did not converge: counted, not scored
            rows = {"failed": str(exc).strip().splitlines()[-1]}
        tmp = done.with_suffix(".part")
        tmp.write_text(json.dumps(rows) + "\n")
        tmp.replace(done)
        (folder / log).unlink()
        return rows

    with ThreadPoolExecutor(workers) as pool:
        runs, failed = [], []
        for seed, rows in zip(range(1, seeds + 1), pool.map(one, range(1, seeds + 1)), strict=True):
            if "failed" in rows:
                failed.append(seed)
                print(f"seed {seed}: the fit failed ({rows['failed']})", flush=True)
                continue
            runs.append(rows)
            zs = " ".join(f"{p} {r['z'] if r['z'] is not None else math.nan:+.2f}"
                          for p, r in rows.items())  # fmt: skip
            print(f"seed {seed}: {zs}", flush=True)
    drawn, seeds = seeds, len(runs)  # excitations, and the fits among them that converged
    lost = f"; the fit failed on seed(s) {', '.join(map(str, failed))}" if failed else ""
    lines = [
        f"\n## {name}: {seeds} noisy excitations (sensor noise 0.5 counts, seeds 1-{drawn}{lost})",
        "| parameter | truth | covered | z mean | z std | max abs z |",
        "|---|---|---|---|---|---|",
    ]
    summary = {}
    for p in runs[0]:
        z = np.array([math.nan if r[p]["z"] is None else r[p]["z"] for r in runs], float)
        cover = sum(r[p]["covered"] for r in runs)
        summary[p] = {"covered": cover, "of": seeds, "z_mean": float(np.nanmean(z)),
                      "z_std": float(np.nanstd(z, ddof=1)) if seeds > 1 else math.nan,
                      "z_max": float(np.nanmax(np.abs(z)))}  # fmt: skip
        s = summary[p]
        lines.append(f"| {p} | {true[p]:.4g} | {cover}/{seeds} | {s['z_mean']:+.2f} | "
                     f"{s['z_std']:.2f} | {s['z_max']:.2f} |")  # fmt: skip
    total = sum(s["covered"] for s in summary.values())
    lines.append(f"all intervals: {total} of {seeds * len(summary)} cover "
                 f"({total / (seeds * len(summary)):.1%}; 95 % expected)")  # fmt: skip
    print("\n".join(lines))
    out = folder / "coverage.json"
    result = {"rig": name, "seeds": seeds, "failed_seeds": failed, "parameters": summary}
    out.write_text(json.dumps(result, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--coverage", type=int, metavar="N", help="coverage study of N seeds")
    parser.add_argument("--rig", choices=sorted(RIGS), default="weak-motor")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    if args.coverage is not None:
        if not 1 <= args.coverage <= 1000:
            parser.error("--coverage takes 1 to 1000 seeds")
        return coverage(args.rig, args.coverage, max(1, args.workers))
    OUT.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    for name, (_, fix) in RIGS.items():
        folder = OUT / name
        folder.mkdir(exist_ok=True)
        truth = truth_of(name)
        (folder / "truth.toml").write_text(truth.to_toml())
        started = time.perf_counter()
        ctrlbox(*PRBS, *NOISY, "--record", "sim.rrd", cwd=folder)
        ctrlbox("excite", "--signal", "multisine", "--amplitude", "1.5", "--duration", "10",
                *NOISY, "--record", "held-out.rrd", cwd=folder)  # fmt: skip
        tlog = hw_excite(folder, "truth.toml")
        rig: dict = {"truth": {n: getattr(truth, n) for n in ESTIMATED}, "fits": {}}
        for log, out in (("sim.rrd", "sim-id.toml"), (tlog.name, "hw-id.toml")):
            fit = ctrlbox("identify", log, "--out", out, *fix, "--validate", "held-out.rrd",
                          cwd=folder)  # fmt: skip
            rows = z_scores(fit, rig["truth"])
            held = fit["validation"][0]
            closed = {}
            for design in (out, "paper"):
                run = ctrlbox("run", "-c", "lqr", "--task", "stabilize", "--episodes", "30",
                              "--batch-size", "30", "--params", design, "--plant", "truth.toml",
                              cwd=folder)  # fmt: skip
                closed[design] = {
                    "return_mean": run["return_mean"],
                    "return_std": run["return_std"],
                    "terminated": sum(run["terminated"]),
                }
            rig["fits"][log] = {
                "parameters": rows,
                "sigma_mrad": fit["sigma_rad"] * 1e3,
                "fisher_condition": fit["fisher_condition"],
                "held_out_fit_percent": held["fit_percent"],
                "held_out_horizon_mrad": {
                    k: [v * 1e3 for v in vals] for k, vals in held["horizon_rad"].items()
                },
                "closed_loop": closed,
            }
        rig["seconds"] = time.perf_counter() - started
        results[name] = rig
        print(report(name, rig), flush=True)
    (OUT / "identify-acceptance.json").write_text(json.dumps(results, indent=1) + "\n")


def report(name: str, rig: dict) -> str:
    lines = [f"\n## {name} ({rig['seconds']:.0f} s)"]
    for log, f in rig["fits"].items():
        lines.append(
            f"\n{log}: σ {f['sigma_mrad']:.3g} mrad, Fisher condition {f['fisher_condition']:.3g}"
        )
        lines.append("| parameter | truth | estimate | rel. error | z | 95 % covers |")
        lines.append("|---|---|---|---|---|---|")
        for p, r in f["parameters"].items():
            rel = f"{r['rel_error']:+.2%}" if r["rel_error"] is not None else "-"
            z = f"{r['z']:+.2f}" if r["z"] is not None else "-"
            lines.append(
                f"| {p} | {r['truth']:.4g} | {r['estimate']:.4g} | {rel} | {z} | {r['covered']} |"
            )
        fp = f["held_out_fit_percent"]
        lines.append(
            f"held-out fit % (θ, α): identified {fp['identified'][0]:.1f}, "
            f"{fp['identified'][1]:.1f}; nominal {fp['nominal'][0]:.1f}, {fp['nominal'][1]:.1f}"
        )
        for design, c in f["closed_loop"].items():
            lines.append(
                f"LQR designed on {design}: return {c['return_mean']:.3f} ± {c['return_std']:.3f},"
                f" fell in {c['terminated']} of 30"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
