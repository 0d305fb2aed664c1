"""The scripts' command lines: ``--help`` is quick, imports neither Drake nor torch, documents
every option and shows its default; a pipeline stage without its inputs says what to run.

Budget: ~15 s (one ``--help`` subprocess per script, one pipeline refusal).
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from drake_funnels import cli

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted([*(ROOT / "tools").glob("*.py"), *(ROOT / "diagrams").glob("*.py")])
HEAVY = ("pydrake", "torch", "numba", "matplotlib")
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
    assert len(SCRIPTS) >= 12
    assert {"highway_pipeline", "quadrotor_primitives"} <= {p.stem for p in SCRIPTS}


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_help_imports_nothing_heavy(path):
    result = subprocess.run(
        [sys.executable, "-X", "importtime", str(path), "--help"],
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
    assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_option_has_help_and_shows_its_default(path):
    parser = load_script(path).build_parser()
    assert issubclass(parser.formatter_class, cli.HelpFormatter)
    blocks = option_blocks(parser.format_help())
    options = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    assert options
    for action in options:
        name = action.option_strings[0] if action.option_strings else action.dest
        assert action.help and action.help.strip(), f"{path.name} {name}: no help"
        block = blocks[name]
        if action.nargs == 0:  # a flag
            assert "(default:" not in block, (path.name, name)
        elif action.default is None:  # its help says what it falls back to
            assert "default" in action.help, f"{path.name} {name}: what is the default?"
        else:
            shown = "".join(f"(default: {action.default})".split())
            assert shown in block, f"{path.name} {name}: {shown} not in {block}"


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


@pytest.fixture(scope="module")
def highway_pipeline():
    return load_script(ROOT / "tools" / "highway_pipeline.py")


def test_pipeline_scale_names(highway_pipeline):
    assert tuple(highway_pipeline.SCALES) == highway_pipeline.SCALE_NAMES
    assert highway_pipeline.SCALES is highway_pipeline.scales()


def test_stage_without_its_inputs_says_what_to_run(highway_pipeline, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["--stages", "bound", "--out", str(out), "--scale", "tiny"]
    with pytest.raises(SystemExit) as raised:
        highway_pipeline.main([*argv, "--backend", "inprocess", "--no-progress"])
    assert raised.value.code == 2
    captured = capsys.readouterr()
    message = captured.err
    assert message.count("\n") == 1 and "Traceback" not in message, message
    assert str(out / "funnels" / "prior.npz") in message
    assert str(out / "funnel_library" / "library.json") in message
    assert "stage 'bound' of variant 'funnels'" in message
    assert "run --stages funnels prior first" in message
    assert "omit --stages" in message
    assert not out.exists() or not any(out.rglob("*")), sorted(out.rglob("*"))

    # The ablation reads no funnel library: its bound needs only its prior.
    with pytest.raises(SystemExit):
        highway_pipeline.main([*argv, "--variants", "nominal", "--backend", "inprocess"])
    message = capsys.readouterr().err
    assert str(out / "nominal" / "prior.npz") in message and "library.json" not in message
    assert "run --stages prior first" in message
