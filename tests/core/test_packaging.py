"""The distribution: side folders install as ctrlbox sub-packages, in editable and wheel form."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SUBPACKAGES = ("ctrlbox.hw", "ctrlbox.learned", "ctrlbox.analysis")


def test_editable_install_maps_the_side_folders():
    import importlib

    for name in SUBPACKAGES:
        module = importlib.import_module(name)
        folder = name.split(".")[1]
        assert Path(module.__file__).resolve() == ROOT / folder / "__init__.py"


def test_built_wheel_holds_and_imports_the_subpackages(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", tmp_path, ROOT],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("ctrlbox-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for required in (
        "ctrlbox/hw/__init__.py",
        "ctrlbox/learned/__init__.py",
        "ctrlbox/analysis/__init__.py",
        "ctrlbox/analysis/grid/commands.py",
        "ctrlbox/analysis/report/build.py",
        "ctrlbox/model/furuta.xml",
        "ctrlbox/analysis/paper_values.toml",
        "ctrlbox/cli.py",
    ):
        assert required in names
    assert not any(n.startswith(("hw/", "learned/", "analysis/", "tests/")) for n in names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    assert "[ctrlbox.controllers]" in text and "[ctrlbox.targets]" in text
    assert "ctrlbox = ctrlbox.cli:main" in text

    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", site, wheel],
        check=True,
        capture_output=True,
    )
    code = (
        "import ctrlbox, ctrlbox.hw, ctrlbox.learned, ctrlbox.analysis, ctrlbox.model.mujoco_twin;"
        "import ctrlbox.analysis.grid.commands, ctrlbox.analysis.report.command;"
        f"assert ctrlbox.__file__.startswith({str(site)!r}), ctrlbox.__file__;"
        "from ctrlbox.model.mujoco_twin import load_xml; assert '<mujoco' in load_xml();"
        "from ctrlbox.analysis.results_table import PAPER_VALUES, load_paper_values;"
        "assert load_paper_values(PAPER_VALUES)['expert'], PAPER_VALUES"
    )
    # Run outside the source tree so that only the installed wheel can be imported.
    subprocess.run(
        [sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(site)!r}); {code}"],
        check=True,
        cwd=tmp_path,
    )
