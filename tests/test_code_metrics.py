"""``tools/code_metrics.py`` on tiny synthetic trees: cycles, private names, imports inside
functions, sizes and the disturbance box's walk.

Budget: < 1 s (static parsing only).
"""

from __future__ import annotations

import importlib.util
import json
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def metrics():
    path = ROOT / "tools" / "code_metrics.py"
    spec = importlib.util.spec_from_file_location("_code_metrics", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def write_tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


def test_import_cycle_found_and_non_cycle_not(metrics, tmp_path):
    root = write_tree(
        tmp_path,
        {
            "drake_funnels/__init__.py": "",
            "drake_funnels/a.py": "from drake_funnels import b\n",
            "drake_funnels/b.py": "def f():\n    from drake_funnels.a import x\n",
            "drake_funnels/c.py": "import drake_funnels.a as a\n",
            "drake_funnels/sub/__init__.py": "from drake_funnels.sub.d import y\n",
            "drake_funnels/sub/d.py": "from drake_funnels.c import z\n",
        },
    )
    cycles = metrics.measure(root)["import_cycles"]
    assert cycles["module_level"] == []
    (cycle,) = cycles["with_function_imports"]
    assert cycle["modules"] == ["drake_funnels.a", "drake_funnels.b"]
    assert {e["at"] for e in cycle["edges"]} == {"drake_funnels/a.py:1", "drake_funnels/b.py:2"}


def test_private_names_across_modules_only(metrics, tmp_path):
    root = write_tree(
        tmp_path,
        {
            "drake_funnels/__init__.py": "",
            "drake_funnels/a.py": """\
                _hidden = 1
                __version__ = "0"
                y = _hidden + 1  # the module's own name
            """,
            "drake_funnels/b.py": """\
                from drake_funnels.a import _hidden, __version__
                from drake_funnels import a
                z = a._hidden + a.__version__
            """,
            "tools/t.py": "import drake_funnels.a as iv\nprint(iv._hidden, getattr(iv, '_x'))\n",
            "tests/test_t.py": "import drake_funnels.a\nv = drake_funnels.a._hidden\n",
        },
    )
    private = metrics.measure(root)["private_names"]
    found = [(u["at"], u["kind"]) for u in private["package"]["occurrences"]]
    assert found == [("drake_funnels/b.py:1", "import"), ("drake_funnels/b.py:3", "attribute")]
    assert private["package"]["names"] == ["drake_funnels.a._hidden"]
    assert private["tools"]["by_kind"] == {"attribute": 1, "string": 1}
    assert private["tests"]["total"] == 1


def test_function_import_found_with_its_comment(metrics, tmp_path):
    root = write_tree(
        tmp_path,
        {
            "drake_funnels/__init__.py": "",
            "drake_funnels/a.py": """\
                import json


                def load():
                    # Ray is optional
                    try:
                        import ray
                    except ImportError:
                        ray = None
                    from drake_funnels import b  # keeps --help fast
                    import sys
                    n = len(sys.argv)
                    import os
                    return ray, b, os, json, n
            """,
            "drake_funnels/b.py": "",
        },
    )
    found = metrics.measure(root)["function_imports"]["package"]
    assert (found["total"], found["own"], found["commented"], found["guarded"]) == (4, 1, 3, 1)
    by_line = {o["at"]: o for o in found["occurrences"]}
    assert by_line["drake_funnels/a.py:7"]["comment"] == "Ray is optional"  # above its try
    assert by_line["drake_funnels/a.py:7"]["guarded"]
    assert by_line["drake_funnels/a.py:10"]["comment"] == "keeps --help fast"
    assert by_line["drake_funnels/a.py:10"]["own"]
    assert by_line["drake_funnels/a.py:11"]["comment"] == "keeps --help fast"  # its block's
    assert by_line["drake_funnels/a.py:13"]["comment"] is None
    assert by_line["drake_funnels/a.py:13"]["function"] == "load"


def test_sizes(metrics, tmp_path):
    root = write_tree(
        tmp_path,
        {
            "drake_funnels/__init__.py": '"""Re-exports."""\nfrom drake_funnels.a import f\n',
            "drake_funnels/a.py": """\
                class C:
                    def method(self):
                        def inner():
                            return 1

                        return inner()


                def f():
                    return 2
            """,
            "drake_funnels/b.py": "x = 1\n",
            "drake_funnels/empty.py": "",
        },
    )
    sizes = metrics.measure(root)["sizes"]
    assert sizes["largest_modules"][0] == {"file": "drake_funnels/a.py", "lines": 10}
    assert sizes["largest_functions"][0] == {
        "at": "drake_funnels/a.py:2",
        "name": "C.method",
        "lines": 5,
    }
    assert sizes["largest_classes"][0]["lines"] == 6
    assert (sizes["median_module_lines"], sizes["median_of"]) == (5.5, 2)


def test_disturbance_walk_define_derive_read(metrics, tmp_path):
    root = write_tree(
        tmp_path,
        {
            "drake_funnels/__init__.py": "",
            "drake_funnels/car.py": """\
                DISTURBANCE_BOUND = [1.0]
                DISTURBANCE_BOX = Box(DISTURBANCE_BOUND)
                HALF = DISTURBANCE_BOX.scaled(0.5)
            """,
            "tools/t.py": """\
                from drake_funnels import car
                bound = 0.8 * car.DISTURBANCE_BOUND
                print(car.DISTURBANCE_BOUND.tolist(), funnel.disturbance_bound, plan.disturbance)
                width = 2 * car.DISTURBANCE_BOX.half_widths
            """,
            "tests/test_t.py": "from drake_funnels import car\nb = car.DISTURBANCE_BOUND\n",
        },
    )
    walk = metrics.measure(root)["disturbance_walk"]
    groups = {g: [o["at"] for o in found] for g, found in walk["occurrences"].items()}
    assert groups == {
        "define": ["drake_funnels/car.py:1", "drake_funnels/car.py:2"],
        "derive": ["drake_funnels/car.py:3", "tools/t.py:2", "tools/t.py:4"],
        "re-read": ["drake_funnels/car.py:2", "tools/t.py:3", "tools/t.py:3"],
        "re-read?": ["tools/t.py:3"],
        "self": [],
    }
    assert walk["by_scope"]["tools"]["derive"] == 2


def test_main_writes_the_json(metrics, tmp_path, capsys):
    root = write_tree(tmp_path, {"drake_funnels/__init__.py": "", "drake_funnels/a.py": "x = 1\n"})
    out = tmp_path / "metrics.json"
    returned = metrics.main(["--root", str(root), "--json", str(out)])
    assert json.loads(out.read_text()) == returned
    assert "1. import cycles" in capsys.readouterr().out
