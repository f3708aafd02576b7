"""The shell examples of README.md, as a test runs them (tests/docs/test_readme_examples.py).

What counts as an example: a command of a fenced ```bash, ```sh, ```shell or ```console block.

- Lines ending in a backslash are joined with the next; a ``#`` comment (outside quotes) is cut
  off; comment-only and blank lines are dropped.
- In a ``console`` block a command starts with ``$ ``; in the others a line is a command only if
  its first word (after ``VAR=value`` assignments) is one of ``COMMAND_WORDS``: anything else is
  output shown beside the commands.
- A command ending in ``&`` runs in the background. ``ctrlbox emulate ... --link NAME &`` is an
  emulator: every later command with ``--port NAME`` needs it (the most recent one of that name),
  and the runner starts it before that command and stops it after. A ``--port /dev/...`` is a
  real rig: skipped as hardware.
- Tags in a command's comment (any of its lines), in square brackets:
  ``[long: why]`` skipped as long (hours, or it needs what a long one makes),
  ``[hardware: what]`` skipped as needing hardware (a rig, a rig's log, a cluster, a display),
  ``[needs: vulkan]`` skipped where that is missing (also ``mcu``: avr-gcc and simavr),
  ``[timeout: 600 s]`` its time limit (default ``DEFAULT_TIMEOUT_S``),
  ``[exit: 1]`` the exit status it is expected to end with (default 0).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_TIMEOUT_S = 120.0
SHELL_LANGS = ("bash", "sh", "shell", "console")
COMMAND_WORDS = frozenset(
    {
        "ctrlbox",
        "make",
        "nice",
        "python",
        "python3",
        "git",
        "pip",
        "mavlogdump.py",
        "rerun",
        "printf",
    }
)
TAG = re.compile(r"\[(long|hardware|needs|timeout|exit)(?::\s*([^\]]*))?\]")
FENCE_OPEN = re.compile(r"^\s*(```+|~~~+)\s*([\w+-]*)")
ASSIGNMENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*=")
KNOWN_NEEDS = frozenset({"vulkan", "mcu"})
SOURCE_ENV = "CTRLBOX_README_SOURCE"
REPO = Path(__file__).resolve().parents[2]


class ExtractError(ValueError):
    """A README line the extractor cannot read (a tag it does not know, a bad time limit)."""


@dataclass
class Example:
    """One command of README.md.

    ``line`` is the README line its first line is on; ``command`` the joined command without its
    comments (and without a trailing ``&``); ``comment`` its comments joined.
    """

    line: int
    command: str
    comment: str = ""
    background: bool = False
    link: str | None = None  # an emulator's --link
    port: str | None = None  # the --port it talks to
    emulator: Example | None = None  # the emulator it needs
    long: str | None = None
    hardware: str | None = None
    needs: tuple[str, ...] = ()
    timeout_s: float = DEFAULT_TIMEOUT_S
    expect_exit: int = 0
    problem: str | None = None  # why it cannot be run as written (the test fails on it)
    dependents: list[int] = field(default_factory=list)

    @property
    def is_emulator(self) -> bool:
        return self.link is not None

    @property
    def classification(self) -> str:
        """run, needs emulator, emulator (background), skipped as long, skipped as hardware."""
        if self.problem:
            return "unrunnable"
        if self.hardware:
            return "skipped as hardware"
        if self.long:
            return "skipped as long"
        if self.is_emulator:
            return "emulator (background)"
        if self.emulator is not None:
            return "needs emulator"
        return "run"

    @property
    def id(self) -> str:
        """``L<line>-<first words>``: a failure names the example."""
        words = []
        for word in self.command.split():
            word = re.sub(r"[^A-Za-z0-9_.=+:]+", "_", word.lstrip("-")).strip("_")
            if word:
                words.append(word)
            if len(words) == 4:
                break
        return f"L{self.line}-" + "-".join(words)

    def describe(self) -> str:
        what = self.classification
        if self.long:
            what += f" ({self.long})" if self.long != "long" else ""
        elif self.hardware:
            what += f" ({self.hardware})" if self.hardware != "hardware" else ""
        elif self.emulator is not None:
            what += f" (line {self.emulator.line}, --link {self.emulator.link})"
        elif self.is_emulator:
            what += f" (for lines {', '.join(map(str, self.dependents)) or 'none'})"
        extra = []
        if self.needs:
            extra.append("needs " + ", ".join(self.needs))
        if self.expect_exit:
            extra.append(f"exit {self.expect_exit}")
        if self.problem:
            extra.append(self.problem)
        if not (self.long or self.hardware):
            extra.insert(0, f"limit {self.timeout_s:g} s")
        return f"{self.id}: {what}" + (f", {', '.join(extra)}" if extra else "")


def split_comment(line: str) -> tuple[str, str]:
    """(code, comment) of one shell line: a ``#`` that starts a word outside quotes."""
    quote = None
    i = 0
    while i < len(line):
        c = line[i]
        if quote:
            if c == "\\" and quote == '"':
                i += 2
                continue
            if c == quote:
                quote = None
        elif c == "\\":
            i += 2
            continue
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1] in " \t;&|("):
            return line[:i].rstrip(), line[i + 1 :].strip()
        i += 1
    return line.rstrip(), ""


def _first_word(code: str) -> str:
    try:
        words = shlex.split(code)
    except ValueError:
        words = code.split()
    for word in words:
        if not ASSIGNMENT.match(word):
            return word.rsplit("/", 1)[-1]
    return ""


def shell_blocks(text: str) -> list[tuple[str, list[tuple[int, str]]]]:
    """(language, [(line number, line)]) of every fenced shell block."""
    blocks = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE_OPEN.match(lines[i])
        if not m:
            i += 1
            continue
        fence, lang = m.group(1), m.group(2).lower()
        body = []
        i += 1
        while i < len(lines) and not lines[i].strip().startswith(fence):
            body.append((i + 1, lines[i]))
            i += 1
        i += 1
        if lang in SHELL_LANGS:
            blocks.append((lang, body))
    return blocks


def _apply_tags(ex: Example) -> None:
    for name, value in TAG.findall(ex.comment):
        value = value.strip()
        if name == "long":
            ex.long = value or "long"
        elif name == "hardware":
            ex.hardware = value or "hardware"
        elif name == "needs":
            needs = tuple(v.strip() for v in value.split(",") if v.strip())
            unknown = set(needs) - KNOWN_NEEDS
            if unknown:
                raise ExtractError(f"README line {ex.line}: [needs: {value}]: unknown {unknown}")
            ex.needs += needs
        elif name == "timeout":
            m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(s|min|h)?", value)
            if not m:
                raise ExtractError(f"README line {ex.line}: [timeout: {value}]: say 600 s")
            scale = {"s": 1, None: 1, "min": 60, "h": 3600}[m.group(2)]
            ex.timeout_s = float(m.group(1)) * scale
        elif name == "exit":
            if not value.isdigit():
                raise ExtractError(f"README line {ex.line}: [exit: {value}]: say a number")
            ex.expect_exit = int(value)


def _option(words: list[str], name: str) -> str | None:
    for i, word in enumerate(words):
        if word == name and i + 1 < len(words):
            return words[i + 1]
        if word.startswith(name + "="):
            return word.split("=", 1)[1]
    return None


def extract(text: str) -> list[Example]:
    """Every example of a markdown text, in order, emulator dependencies resolved."""
    examples: list[Example] = []
    for lang, body in shell_blocks(text):
        pending: tuple[int, list[str], list[str]] | None = None  # first line, codes, comments
        for number, raw in body:
            line = raw
            if pending is None:
                stripped = line.strip()
                if lang == "console":
                    if not stripped.startswith("$ "):
                        continue  # output
                    line = stripped[2:]
                code, comment = split_comment(line)
                if not code.strip():
                    continue  # comment-only or blank
                if lang != "console" and _first_word(code) not in COMMAND_WORDS:
                    continue  # output
                pending = (number, [], [])
            else:
                code, comment = split_comment(line)
            pending[1].append(code.strip())
            if comment:
                pending[2].append(comment)
            if code.endswith("\\"):
                pending[1][-1] = code[:-1].strip()
                continue
            first, codes, comments = pending
            pending = None
            command = " ".join(c for c in codes if c)
            background = command.endswith("&") and not command.endswith("&&")
            if background:
                command = command[:-1].rstrip()
            ex = Example(first, command, " ".join(comments), background=background)
            _apply_tags(ex)
            examples.append(ex)
    _resolve(examples)
    return examples


def _resolve(examples: list[Example]) -> None:
    emulators: dict[str, Example] = {}
    for ex in examples:
        try:
            words = shlex.split(ex.command)
        except ValueError as e:
            ex.problem = f"cannot split the command: {e}"
            continue
        if ex.background:
            if words[:2] == ["ctrlbox", "emulate"] and _option(words, "--link"):
                ex.link = _option(words, "--link")
                emulators[ex.link] = ex
                if "--mcu" in words and "mcu" not in ex.needs:
                    ex.needs += ("mcu",)
            else:
                ex.problem = "a background command that is not `ctrlbox emulate --link NAME &`"
            continue
        port = _option(words, "--port")
        if port is None:
            continue
        ex.port = port
        if port.startswith("/dev/"):
            ex.hardware = ex.hardware or f"a rig on {port}"
        elif port in emulators:
            ex.emulator = emulators[port]
            ex.emulator.dependents.append(ex.line)
            ex.needs += tuple(n for n in ex.emulator.needs if n not in ex.needs)
            if ex.emulator.hardware and not ex.hardware:
                ex.hardware = ex.emulator.hardware
        elif not (ex.long or ex.hardware):
            ex.problem = f"--port {port}: no `ctrlbox emulate --link {port} &` above it"


def readme_source() -> str:
    """Which README and code the audit runs: HEAD (a fresh clone) or the working tree's."""
    source = os.environ.get(SOURCE_ENV, "head")
    if source not in ("head", "worktree"):
        raise ValueError(f"{SOURCE_ENV}={source}: say head or worktree")
    return source


def readme_text() -> str:
    """The README the clone will have: HEAD's, or the working tree's."""
    if readme_source() == "worktree":
        return (REPO / "README.md").read_text()
    return subprocess.run(
        ["git", "-C", str(REPO), "show", "HEAD:README.md"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout


def tail(path: Path, lines: int = 40) -> str:
    """The last lines of a log."""
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
