"""tools/funnel_arrays.py: a dump of the car's interval library, and the bitwise comparison."""

from __future__ import annotations

import runpy
from pathlib import Path

import numpy as np
import pytest

TOOL = runpy.run_path(
    str(Path(__file__).resolve().parents[1] / "tools" / "funnel_arrays.py"), run_name="tool"
)


@pytest.fixture(scope="module")
def dump(tmp_path_factory):
    from drake_funnels.robots import car

    out = tmp_path_factory.mktemp("dump")
    arrays = TOOL["library_arrays"](car.funnel_library())
    np.savez(out / "car_interval.npz", **arrays)
    return out, arrays


def test_a_dump_holds_every_funnel_array(dump):
    _, arrays = dump
    for name in ("left", "keep", "right"):
        for key in ("interval_lo", "interval_hi", "times", "arrays/outlet_generators"):
            assert f"{name}/{key}" in arrays
    assert "inlet/M" in arrays


def test_one_ulp_is_a_difference(dump, tmp_path):
    out, arrays = dump
    assert TOOL["differences"](out, out) == []
    moved = dict(arrays)
    moved["keep/interval_hi"] = np.nextafter(moved["keep/interval_hi"], np.inf)
    np.savez(tmp_path / "car_interval.npz", **moved)
    (found,) = TOOL["differences"](out, tmp_path)
    assert "keep/interval_hi differs" in found
    assert TOOL["main"](["--compare", str(out), str(tmp_path)]) == 1
