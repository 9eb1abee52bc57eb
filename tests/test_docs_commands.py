"""Every `swarm ...` command the docs tell a user to run parses with the real parser.

Nothing is run: each command of a ```bash block, and each inline `swarm ...` span, goes through
``swarm.cli.build_parser()``, so a renamed or removed flag, a changed choice or type, or a
subcommand that is gone breaks this test instead of the reader's first try.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "BENCHMARKS.md", "docs/rules.md", "docs/runtime-performance.md",
        "policy/checkpoints/README.md", "policy/checkpoints/experiments/README.md"]
PLACEHOLDER = re.compile(r"^(<[^>]*>|[A-Z][A-Z0-9_*+]*)$")
"""A word the docs stand for a value (`--robot K`, `X Y`, `<run>`, `I*1000+J`)."""


def doc_commands(text: str) -> list[tuple[int, str, bool]]:
    """``(line, command, complete)`` for each `swarm ...` command in ``text``: every line of a
    ```bash block (complete: it must parse as it stands) and every inline span (which may
    name a command or a flag without all it needs, e.g. `swarm eval --json`)."""
    out: list[tuple[int, str, bool]] = []
    for m in re.finditer(r"```(?:bash|sh)\n(.*?)```", text, re.S):
        first = text[: m.start()].count("\n") + 2
        for i, line in enumerate(m.group(1).replace("\\\n", " \n").splitlines()):
            for part in line.split("#", 1)[0].split("&&"):
                if part.strip().startswith("swarm "):
                    out.append((first + i, " ".join(part.split()), True))
    prose = re.sub(r"```.*?```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S)
    for m in re.finditer(r"`([^`]+)`", prose):
        span = " ".join(m.group(1).split())
        if span.startswith("swarm "):
            out.append((prose[: m.start()].count("\n") + 1, span.split(" | ")[0], False))
    return out


def _command_parser(parser: argparse.ArgumentParser, words: list[str]) -> argparse.ArgumentParser:
    """The innermost (sub)command parser the leading words of ``words`` name."""
    for w in words:
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or w not in sub.choices:
            break
        parser = sub.choices[w]
    return parser


def _argv(parser: argparse.ArgumentParser, command: str) -> list[str]:
    """``command`` less `swarm`, its optional parts ([--shield]) written out, `...` dropped and
    each placeholder replaced by a value of its argument's choices or type."""
    words = [w for w in shlex.split(re.sub(r"\[([^\]]*)\]", r"\1", command))[1:] if w != "..."]
    own = _command_parser(parser, words)
    out: list[str] = []
    for w in words:
        if PLACEHOLDER.match(w):
            action = own._option_string_actions.get(out[-1]) if out else None
            if action is not None and action.choices:
                w = str(next(iter(action.choices)))
            else:
                w = "1"  # an int, a float or a name
        out.append(w)
    return out


def _cases() -> list[tuple[str, int, str, bool]]:
    return [(doc, line, cmd, complete) for doc in DOCS if (ROOT / doc).is_file()
            for line, cmd, complete in doc_commands((ROOT / doc).read_text())]


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    from swarm.cli import build_parser

    return build_parser()


def test_the_docs_have_commands_to_check() -> None:
    cases = _cases()
    assert sum(complete for *_, complete in cases) >= 20, "the ```bash blocks' commands were not found"
    assert ("README.md", "swarm sim --map floorplan --robots 5") in {(d, c) for d, _, c, _ in cases}


@pytest.mark.parametrize(("doc", "line", "command", "complete"), _cases())
def test_a_documented_command_parses(parser, doc: str, line: int, command: str, complete: bool) -> None:
    argv = _argv(parser, command)
    own = _command_parser(parser, argv)
    assert own is not parser, f"{doc}:{line}: `{command}`: no such swarm command"
    for w in argv:  # spelled out in full: argparse would take a prefix of a renamed flag
        flag = w.split("=", 1)[0]
        if flag.startswith("--"):
            assert flag in own._option_string_actions, (
                f"{doc}:{line}: `{command}`: {own.prog} has no {flag} (see {own.prog} --help)")
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            _, extra = parser.parse_known_args(argv)
    except SystemExit:
        said = err.getvalue().strip()
        # a span that names a command or one of its flags, not all a run of it needs
        mention = not complete and ("the following arguments are required" in said
                                    or (said.endswith("expected one argument (see --help)") and argv[-1].startswith("-")))
        assert mention, f"{doc}:{line}: `{command}` does not parse: {said}"
        return
    assert not extra, f"{doc}:{line}: `{command}`: {own.prog} takes no {' '.join(extra)}"


@pytest.mark.parametrize("bad", ["swarm sim --max-tick 6000", "swarm sim --decider greedy-conn --pacing lead",
                                 "swarm eval --policy default --episodes many", "swarm launch --robots 5 --viwer",
                                 "swarm trian imitate --quick"])
def test_a_wrong_command_is_caught(parser, bad: str) -> None:
    """The check itself can fail: a misspelt flag (argparse would take it as a prefix), a bad
    choice or type, a flag the command lacks, a command that does not exist."""
    with pytest.raises(AssertionError):
        test_a_documented_command_parses(parser, "x.md", 1, bad, True)
