"""A README audit that cannot drift: every shell example of README.md, run on a fresh clone.

The examples are extracted from README.md (tests/docs/readme_examples.py says how, and the tags
a command's comment may carry), one test each, named by README line and first words. Each runs
in a ``git clone --local`` of HEAD (``CTRLBOX_README_SOURCE=worktree``: with the working tree's
changes; tests/docs/conftest.py) within its time limit and must end with the status it expects
(0 unless tagged ``[exit: N]``); one that needs an emulator gets its own, started from the README's
``ctrlbox emulate --link NAME &`` line before it and stopped after. Examples tagged ``[long: ...]``
or ``[hardware: ...]`` (and any ``--port /dev/...``) are skipped and counted in the summary.
``make readme-examples`` runs this file; the extractor's own tests are not slow.
"""

from __future__ import annotations

import pytest
from readme_examples import ExtractError, extract, readme_text, split_comment, tail

try:
    EXAMPLES = extract(readme_text())
    EXTRACT_ERROR = None
except ExtractError as e:  # a bad tag: one failing test that says so
    EXAMPLES, EXTRACT_ERROR = [], str(e)

SYNTHETIC = """\
# A title

```sh
# a comment line, dropped
ctrlbox run --controller lqr \\
    --task stabilize --episodes 3   # three episodes
Return 5.99 +- 0.01                 (output, not a command)
make grid   # [long: hours of CPU] runs the grid

ctrlbox emulate --link rig --initial upright &
ctrlbox run -c lqr --target hw --port rig \\
    --duration 60  # [timeout: 5 min]
ctrlbox run -c lqr --target hw --port /dev/ttyACM0
ctrlbox replay rig.tlog  # [hardware: a rig's log] '#' in quotes: "a # b"
ctrlbox grid verify x.toml cell  # [exit: 1] not reproduced
ctrlbox replay a.rrd --screenshot a.png  # [needs: vulkan]
ctrlbox emulate --mcu --link mcu &
ctrlbox run -c lqr --target hw --port mcu
```

```python
ctrlbox run --not-shell
```

```console
$ ctrlbox doctor --json
{"output": "not a command"}
$ ctrlbox run --port nowhere
```
"""


def _by_line(examples):
    return {e.line: e for e in examples}


def test_extractor_joins_continuations_and_drops_comments_and_output():
    examples = extract(SYNTHETIC)
    first = examples[0]
    assert (first.line, first.command) == (
        5,
        "ctrlbox run --controller lqr --task stabilize --episodes 3",
    )
    assert first.comment == "three episodes"
    assert first.classification == "run" and first.timeout_s == 120
    commands = [e.command for e in examples]
    assert not any("Return" in c or "comment" in c or "--not-shell" in c for c in commands)
    assert "ctrlbox doctor --json" in commands and not any("output" in c for c in commands)
    assert first.id == "L5-ctrlbox-run-controller-lqr"
    assert len({e.id for e in examples}) == len(examples)


def test_extractor_finds_emulator_dependencies():
    ex = _by_line(extract(SYNTHETIC))
    rig = ex[10]
    assert rig.is_emulator and rig.link == "rig" and rig.background
    assert rig.command == "ctrlbox emulate --link rig --initial upright"
    assert rig.classification == "emulator (background)" and rig.dependents == [11]
    dependent = ex[11]
    assert dependent.emulator is rig and dependent.classification == "needs emulator"
    assert dependent.command.endswith("--port rig --duration 60")
    assert dependent.timeout_s == 300
    mcu = ex[18]
    assert mcu.emulator is ex[17] and "mcu" in mcu.needs and "mcu" in ex[17].needs
    assert ex[13].classification == "skipped as hardware"  # --port /dev/...
    assert "/dev/ttyACM0" in ex[13].hardware
    nowhere = next(e for e in ex.values() if e.port == "nowhere")
    assert nowhere.classification == "unrunnable" and "no `ctrlbox emulate" in nowhere.problem


def test_extractor_honours_tags():
    ex = _by_line(extract(SYNTHETIC))
    assert ex[8].classification == "skipped as long" and ex[8].long == "hours of CPU"
    assert ex[8].command == "make grid"
    assert ex[14].hardware == "a rig's log"
    assert ex[14].command == """ctrlbox replay rig.tlog"""
    assert ex[15].expect_exit == 1 and ex[15].classification == "run"
    assert ex[16].needs == ("vulkan",)
    assert split_comment("""echo '# no' "a # b" x#y # yes""") == (
        """echo '# no' "a # b" x#y""",
        "yes",
    )


def test_extractor_refuses_a_tag_it_cannot_read():
    with pytest.raises(ExtractError, match="line 2"):
        extract("```sh\nctrlbox run  # [timeout: soon]\n```\n")
    with pytest.raises(ExtractError, match="unknown"):
        extract("```sh\nctrlbox run  # [needs: a gpu]\n```\n")


def test_readme_examples_are_readable():
    """Not slow: README's tags parse and every --port has its emulator or is a rig's."""
    assert EXTRACT_ERROR is None, EXTRACT_ERROR
    assert EXAMPLES, "no shell examples found in README.md"
    problems = [f"{e.id}: {e.problem}" for e in EXAMPLES if e.problem]
    assert not problems, problems


@pytest.mark.slow
@pytest.mark.parametrize("example", EXAMPLES, ids=[e.id for e in EXAMPLES])
def test_readme_example(example, readme_clone, readme_record):
    kind = example.classification
    if example.problem:
        readme_record(kind, "failed")
        pytest.fail(f"README line {example.line}: `{example.command}`: {example.problem}")
    if example.hardware:
        readme_record(kind, "skipped")
        pytest.skip(f"needs hardware ({example.hardware})")
    if example.long:
        readme_record(kind, "skipped")
        pytest.skip(f"long ({example.long})" if example.long != "long" else "long")
    missing = readme_clone.needs_missing(example.needs)
    if missing:
        readme_record(kind, "skipped")
        pytest.skip(missing)
    if example.command.split()[0] == "make" and readme_clone.make_ok:
        readme_record(kind, "skipped")
        pytest.skip(readme_clone.make_ok)

    if example.is_emulator:  # it must come up; each dependent example starts its own
        try:
            with readme_clone.emulator(example) as emulator:
                alive = emulator.proc.poll() is None
        except AssertionError:
            readme_record(kind, "failed")
            raise
        readme_record(kind, "passed" if alive else "failed")
        assert alive, f"README line {example.line}: the emulator died:\n{tail(emulator.log)}"
        return

    emulator = None
    try:
        if example.emulator is not None:
            emulator = readme_clone.emulator(example.emulator)
        status, seconds, log = readme_clone.run(example)
    except AssertionError:
        readme_record(kind, "failed")
        raise
    finally:
        if emulator is not None:
            emulator.stop()
    ok = status == example.expect_exit
    readme_record(kind, "passed" if ok else "failed", seconds)
    if status is None:
        pytest.fail(
            f"README line {example.line}: `{example.command}` did not end within its limit of "
            f"{example.timeout_s:g} s (tag [timeout: N s] or [long: why]); last output:\n"
            f"{tail(log)}"
        )
    emulator_log = f"\nemulator:\n{tail(emulator.log, 15)}" if emulator is not None else ""
    assert ok, (
        f"README line {example.line}: `{example.command}` exited {status} (expected "
        f"{example.expect_exit}) after {seconds:.1f} s; last output:\n{tail(log)}{emulator_log}"
    )
