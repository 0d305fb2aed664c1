"""The command lines (``drake-funnels`` and the scripts): ``--help`` is quick, imports neither
Drake nor torch, documents every option and shows its default; a pipeline stage without its
inputs says what to run.

Budget: ~15 s (one ``--help`` subprocess per script and command, one pipeline refusal).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from drake_funnels import __main__ as drake_funnels_command
from drake_funnels import cli
from drake_funnels.pipeline import command as pipeline_command
from drake_funnels.pipeline.names import SCALE_NAMES, SCENARIO_NAMES
from drake_funnels.pipeline.runner import SCENARIOS
from drake_funnels.pipeline.scales import SCALES

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted([*(ROOT / "tools").glob("*.py"), *(ROOT / "diagrams").glob("*.py")])
HEAVY = ("pydrake", "torch", "numba", "matplotlib")
#: ``python -m drake_funnels ...``: the ``drake-funnels`` command's help pages.
COMMANDS = {"drake-funnels": [], "drake-funnels pipeline": ["pipeline"]}
OPTION_LINE = re.compile(r"^  (-\S+)")


def load_script(path: Path):
    spec = importlib.util.spec_from_file_location(f"_cli_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def option_blocks(help_text: str) -> dict[str, str]:
    """``{first option string: its help entry}`` of ``--help``'s text, whitespace removed."""
    blocks, current = {}, None
    for line in help_text.splitlines():
        match = OPTION_LINE.match(line)
        if match:
            current = match[1].rstrip(",")
            blocks[current] = ""
        elif not line.startswith("  ") or not line.strip():
            current = None
        if current is not None:
            blocks[current] += "".join(line.split())
    return blocks


def test_every_script_is_covered():
    assert len(SCRIPTS) >= 11
    assert {"bench_costs", "quadrotor_primitives"} <= {p.stem for p in SCRIPTS}


def _help_imports(argv: list[str]) -> set[str]:
    """The top-level modules ``python -X importtime ARGV --help`` imports (asserting it
    printed a usage)."""
    result = subprocess.run(
        [sys.executable, "-X", "importtime", *argv, "--help"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.startswith("usage:"), result.stdout[:200]
    imported = {
        line.rsplit("|", 1)[-1].strip().split(".")[0]
        for line in result.stderr.splitlines()
        if line.startswith("import time:")
    }
    assert "argparse" in imported  # the import log was read
    return imported


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_help_imports_nothing_heavy(path):
    imported = _help_imports([str(path)])
    assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


@pytest.mark.parametrize("command", COMMANDS)
def test_command_help_imports_nothing_heavy(command):
    imported = _help_imports(["-m", "drake_funnels", *COMMANDS[command]])
    assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


def test_console_script_is_the_command():
    (entry,) = [
        e
        for e in importlib.metadata.entry_points(group="console_scripts")
        if e.name == "drake-funnels"
    ]
    assert entry.value == "drake_funnels.__main__:main"
    assert entry.load() is drake_funnels_command.main


def _check_options(parser: argparse.ArgumentParser, what: str) -> None:
    """Every option of ``parser`` has help, and its help shows its default."""
    assert issubclass(parser.formatter_class, cli.HelpFormatter)
    blocks = option_blocks(parser.format_help())
    options = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    assert options
    for action in options:
        name = action.option_strings[0] if action.option_strings else action.dest
        assert action.help and action.help.strip(), f"{what} {name}: no help"
        block = blocks[name]
        if action.nargs == 0:  # a flag
            assert "(default:" not in block, (what, name)
        elif action.default is None:  # its help says what it falls back to
            assert "default" in action.help, f"{what} {name}: what is the default?"
        else:
            shown = "".join(f"(default: {action.default})".split())
            assert shown in block, f"{what} {name}: {shown} not in {block}"


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_option_has_help_and_shows_its_default(path):
    _check_options(load_script(path).build_parser(), path.name)


def test_pipeline_options_have_help_and_show_their_defaults():
    _check_options(pipeline_command.build_parser(), "drake-funnels pipeline")
    (commands,) = [
        a
        for a in drake_funnels_command.build_parser()._actions
        if isinstance(a, argparse._SubParsersAction)
    ]
    _check_options(commands.choices["pipeline"], "drake-funnels pipeline")


def test_argument_parser_takes_the_docstrings_examples():
    doc = """First line
    of the description.

        python tools/x.py --a 1
        .venv/bin/python tools/x.py --b \\
            --c 2

    Not an example: python tools/x.py.
    """
    parser = cli.argument_parser(doc)
    assert parser.description == "First line\n    of the description."
    assert parser.epilog.splitlines() == [
        "examples:",
        "  python tools/x.py --a 1",
        "  .venv/bin/python tools/x.py --b \\",
        "      --c 2",
    ]
    assert cli.argument_parser("No examples.").epilog is None


def test_drone_defaults_agree_with_drone():
    from drake_funnels.robots import drone

    assert cli.DRONE_FUNNEL_DISTURBANCE_FRACTION == drone.FUNNEL_DISTURBANCE_FRACTION
    assert cli.DRONE_LIBRARY_STEP == drone.LIBRARY_STEP
    assert cli.DRONE_VERIFICATION_STEP == drone.VERIFICATION_STEP


def test_pipeline_names():
    assert tuple(SCALES) == SCALE_NAMES
    assert tuple(SCENARIOS) == SCENARIO_NAMES
    assert all(SCENARIOS[name]().name == name for name in SCENARIO_NAMES)


def test_stage_without_its_inputs_says_what_to_run(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["pipeline", "--stages", "bound", "--out", str(out), "--scale", "tiny"]
    with pytest.raises(SystemExit) as raised:
        drake_funnels_command.main([*argv, "--backend", "inprocess", "--no-progress"])
    assert raised.value.code == 2
    captured = capsys.readouterr()
    message = captured.err
    assert message.count("\n") == 1 and "Traceback" not in message, message
    assert message.startswith("drake-funnels pipeline: stage 'bound'"), message
    assert str(out / "funnels" / "prior.npz") in message
    assert str(out / "funnel_library" / "library.json") in message
    assert "stage 'bound' of variant 'funnels'" in message
    assert "run --stages funnels prior first" in message
    assert "omit --stages" in message
    assert not out.exists() or not any(out.rglob("*")), sorted(out.rglob("*"))

    # The ablation reads no funnel library: its bound needs only its prior.
    with pytest.raises(SystemExit):
        pipeline_command.main([*argv[1:], "--variants", "nominal", "--backend", "inprocess"])
    message = capsys.readouterr().err
    assert str(out / "nominal" / "prior.npz") in message and "library.json" not in message
    assert "run --stages prior first" in message
