"""Every program and every `coop` command answers `--help` with a line of help for each option and argument,
and `--version` with the installed version (issue 15 item 24); `coop replay --speed` without `--raw`, which it
would ignore, is refused."""

from __future__ import annotations

import re
from collections.abc import Callable
from importlib.metadata import version

import pytest

from agent.daemon import main as agent_main
from ego.daemon import main as ego_main
from shared.cli import discover
from shared.cli import main as coop

PROGRAMS: dict[str, Callable[[list[str]], int]] = {"coop-ego": ego_main, "coop-agent": agent_main}
COMMANDS = sorted(discover())


def undocumented(help_text: str) -> list[str]:
    """The entries of argparse's help output (after the first section header) that have no help text: an
    entry is a line indented two spaces; its help follows on the same line after two spaces or on the
    lines below, indented further."""
    entries: list[list[str | bool]] = []
    started = False
    for line in help_text.splitlines():
        if re.match(r"^\S.*:$", line):  # "options:", "positional arguments:"
            started = True
            continue
        if not started or not line.strip():
            continue
        m = re.match(r"^  (\S.*?)(\s{2,}\S.*)?$", line)
        if m and not line.startswith("   "):
            entries.append([m.group(1), m.group(2) is not None])
        elif line.startswith("   ") and entries:
            entries[-1][1] = True
    return [str(name) for name, has_help in entries if not has_help]


def _output(run: Callable[[], object], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as done:
        run()
    assert done.value.code == 0
    return capsys.readouterr().out


def test_the_help_parser_sees_a_missing_help() -> None:
    text = "usage: x [-h]\n\noptions:\n  -h, --help  show this help\n  --epochs EPOCHS\n  --lr LR     the rate\n"
    assert undocumented(text) == ["--epochs EPOCHS"]


@pytest.mark.parametrize("program", list(PROGRAMS))
def test_every_daemon_option_has_help_and_version_works(program: str, capsys: pytest.CaptureFixture[str]) -> None:
    main = PROGRAMS[program]
    text = _output(lambda: main(["--help"]), capsys)
    assert "--version" in text and undocumented(text) == []
    assert _output(lambda: main(["--version"]), capsys).strip() == f"{program} {version('coop')}"


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_option_has_help_and_version_works(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    text = _output(lambda: coop([command, "--help"]), capsys)
    assert "--version" in text and undocumented(text) == []
    assert _output(lambda: coop([command, "--version"]), capsys).strip() == f"coop {command} {version('coop')}"


def test_coop_itself(capsys: pytest.CaptureFixture[str]) -> None:
    assert _output(lambda: coop(["--version"]), capsys).strip() == f"coop {version('coop')}"
    assert len(COMMANDS) >= 20


def test_replay_speed_without_raw_is_refused(tmp_path: object, capsys: pytest.CaptureFixture[str]) -> None:
    assert coop(["replay", "any.mcap", "--speed", "2"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == ("coop replay: --speed: only with --raw; retimed batches follow the target's clock "
                           "(--clock-speed)")
    assert coop(["replay", "any.mcap", "--raw", "--speed", "0"]) == 2
    assert "--speed: expected a factor > 0, got 0.0" in capsys.readouterr().err
