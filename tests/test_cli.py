"""The command lines as a user meets them: help on every option, the subcommand's own usage on a wrong
option, `--version`, `check` over many files, and the README's commands and example mission (issue 22)."""

from __future__ import annotations

import argparse
import importlib
import re
import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

from flight.cli.main import build_parser
from flight.mission import load_mission

REPO = Path(__file__).resolve().parents[1]
DUALTRACK = REPO / ".venv" / "bin" / "dualtrack"
README = (REPO / "README.md").read_text()

# Every program with a command line that a user is told about (README, docs), by the module that parses it.
MODULE_PARSERS = (
    "flight.main",
    "sitl.harness.evaluate_worlds",
    "sitl.harness.generate",
    "sitl.harness.paper_worlds",
    "policies.training.evaluate",
    "policies.training.export",
    "policies.training.model_card",
)


class _Captured(Exception):
    def __init__(self, parser):
        self.parser = parser


def _parser_of(module_name: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser a module's main() builds, caught as it starts to parse (nothing runs)."""

    def capture(self, *args, **kwargs):
        raise _Captured(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_known_args", capture)
    module = importlib.import_module(module_name)
    with pytest.raises(_Captured) as caught:
        module.main([])
    return caught.value.parser


def _undocumented(parser: argparse.ArgumentParser, prog: str) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _undocumented(sub, f"{prog} {name}")
            continue
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue
        if not (action.help or "").strip():
            missing.append(f"{prog} {'/'.join(action.option_strings) or action.dest}")
    return missing


def test_every_option_of_every_command_line_has_help(monkeypatch):
    missing = _undocumented(build_parser(), "dualtrack")
    for name in MODULE_PARSERS:
        missing += _undocumented(_parser_of(name, monkeypatch), name)
    assert not missing, f"options without help: {missing}"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(DUALTRACK), *args], capture_output=True, text=True, timeout=120)


def test_version_is_the_distributions():
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    result = run("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"dualtrack {version}"


@pytest.mark.parametrize("command", ["bench", "train", "check", "sitl"])
def test_a_wrong_option_prints_the_commands_own_usage(command):
    args = [command, "--no-such-option"] + {"train": ["cva"], "check": ["x.yaml"], "sitl": ["x.yaml"]}.get(command, [])
    result = run(*args)
    assert result.returncode == 2
    assert result.stderr.startswith(f"usage: dualtrack {command} ")
    assert f"dualtrack {command}: error: unrecognized arguments: --no-such-option" in result.stderr
    assert "Traceback" not in result.stderr


def test_check_reports_every_file_and_fails_if_any_is_bad(tmp_path):
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: broken\nframe: NED\nstart: [0, 0, -2\n")
    missing = tmp_path / "missing.yaml"
    good = [REPO / "missions" / "beam.yaml", REPO / "missions" / "five_obstacles.yaml"]
    result = run("check", str(good[0]), str(broken), str(missing), str(good[1]))
    assert result.returncode == 2
    assert [line.split(":")[0] for line in result.stdout.splitlines()] == ["beam", "five_obstacles"]
    errors = result.stderr.splitlines()
    assert errors[0].startswith(f"error: invalid mission: {broken}")
    assert errors[1].startswith(f"error: invalid mission: {missing}")
    assert errors[2] == "dualtrack check: 2 of 4 files are invalid"
    assert run("check", *map(str, good)).returncode == 0


def test_check_warns_when_the_sensor_leaves_rows_of_the_policy_blind(tmp_path):
    text = (REPO / "missions" / "five_obstacles.yaml").read_text()
    vlp16 = tmp_path / "vlp16.yaml"
    vlp16.write_text(re.sub(r"(?m)^sensor:.*\n", "", text) + "sensor: {preset: velodyne-vlp16, rate_hz: 10}\n")
    result = run("check", str(vlp16), str(REPO / "missions" / "five_obstacles.yaml"))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("five_obstacles: ") and lines[2].startswith("five_obstacles: ") and len(lines) == 3
    assert lines[1] == (
        "  warning: velodyne-vlp16 (-15 to 15 deg) leaves the policy blind from -30 to -18 deg and from +18 to "
        '+30 deg of elevation: an obstacle only there is not seen (docs/companion.md, "Sensors")'
    )


def _readme_block(after_heading: str, language: str) -> str:
    section = README.split(after_heading, 1)[1]
    return re.search(rf"```{language}\n(.*?)```", section, re.S).group(1)


def test_the_readmes_example_mission_loads(tmp_path):
    example = tmp_path / "example.yaml"
    example.write_text(_readme_block("## Mission format", "yaml"))
    shutil.copytree(REPO / "missions" / "worlds", tmp_path / "worlds")  # its mesh, relative to the file
    mission = load_mission(example)
    assert mission.name == "five_obstacles"
    kinds = [o.kind for o in mission.obstacles]
    assert kinds == ["box", "cylinder", "sphere", "hoop", "mesh", "box"]


def test_the_readme_lists_every_command():
    block = _readme_block("## Commands available now", "sh")
    subparsers = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    listed = set(re.findall(r"dualtrack (\w+)", block))
    assert set(subparsers.choices) <= listed, f"not in the README's list: {set(subparsers.choices) - listed}"
    assert "dualtrack --version" in block
