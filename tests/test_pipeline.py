"""The pipeline end to end at a tiny size on the highway, its resume logic, and the cost
evaluators of policy populations."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from drake_funnels.learning import policy
from drake_funnels.learning.backends import InProcessBackend, ProcessPoolBackend
from drake_funnels.learning.certificate import Certificate
from drake_funnels.learning.evaluation import RolloutCostFactory, hoeffding_interval
from drake_funnels.learning.policy_costs import PolicyCostFactory
from drake_funnels.learning.seeds import SeedPlan, SeedRange
from drake_funnels.pipeline import command
from drake_funnels.pipeline.names import VARIANTS
from drake_funnels.pipeline.scales import SCALES
from drake_funnels.scenarios.highway.scenario import HighwayScenario

DIAGRAMS = Path(__file__).resolve().parents[1] / "diagrams"
TOOLS = DIAGRAMS.parent / "tools"

K = 10
HIGHWAY = HighwayScenario()


@pytest.fixture(scope="module")
def theta():
    return 0.5 * np.random.default_rng(3).standard_normal((3, policy.num_parameters()))


def test_evaluator_costs_in_range_and_backends_agree(theta):
    seeds = np.arange(500, 508)
    factory = PolicyCostFactory(HIGHWAY, K=K, env_chunk=3)
    local = InProcessBackend().evaluate(factory, theta, seeds)
    assert local.shape == (3, 8)
    assert np.all((local >= 0.0) & (local <= 1.0))
    np.testing.assert_allclose(local * K, np.round(local * K), atol=1e-12)  # 1 - k/K
    with ProcessPoolBackend(num_workers=2) as pool:
        np.testing.assert_array_equal(pool.evaluate(factory, theta, seeds), local)
    # Same nominal decisions; a funnel contains its nominal, so it fails at least as early.
    nominal = InProcessBackend().evaluate(
        PolicyCostFactory(HIGHWAY, K=K, funnels=False), theta, seeds
    )
    assert nominal.shape == (3, 8)
    assert np.all(local >= nominal)


def test_rollout_cost_never_exceeds_funnel_cost(theta):
    seeds = np.arange(600, 606)
    base = PolicyCostFactory(HIGHWAY, K=K)
    backend = InProcessBackend()
    C = backend.evaluate(base, theta[:1], seeds)
    c = backend.evaluate(RolloutCostFactory(base, "bang_bang", num_signals=2), theta[:1], seeds)
    assert c.shape == (1, 6)
    assert np.all((c >= 0.0) & (c <= C))


def test_hoeffding_interval():
    lo, hi = hoeffding_interval(np.full(200, 0.3), alpha=0.05)
    half = np.sqrt(np.log(2 / 0.05) / 400)
    np.testing.assert_allclose([lo, hi], [0.3 - half, 0.3 + half])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        hoeffding_interval([0.2, 1.5])


def _outputs(out: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}


def test_tiny_pipeline_end_to_end_and_resume(tmp_path):
    out = tmp_path / "run"
    argv = ["--scale", "tiny", "--out", str(out), "--backend", "inprocess", "--no-progress"]
    first = command.main(argv)
    assert set(first["status"].values()) == {"ran"}
    scale = SCALES["tiny"]
    for variant in VARIANTS:
        d = out / variant
        cert = Certificate.load(d / "certificate.json")
        assert cert.quadratic_bound >= cert.emp_cost
        assert cert.kl_inverse_bound >= cert.emp_cost
        assert (cert.n, cert.m, cert.n_bounds) == (scale.n_bound, scale.m, 1)
        plan = cert.seed_plan
        for a, b in [(plan.prior, plan.bound), (plan.prior, plan.test), (plan.bound, plan.test)]:
            assert a.overlap(b) is None
        assert plan == SeedPlan.from_dict(json.loads((out / "seeds.json").read_text())["seed_plan"])
        # The expert ES starts from saw the prior's seeds only, and its clone is ES's start.
        expert = json.loads((d / "expert.json").read_text())
        assert SeedPlan.from_dict({**plan.to_dict(), "prior": expert["prior_seeds"]}) == plan
        with np.load(d / "expert.npz") as data:
            assert data["oracle_cost"].shape == (scale.n_prior,)
            assert expert["expert_cost_S_hat"] == pytest.approx(data["oracle_cost"].mean())
            assert expert["expert_cost_S_hat"] <= expert["clone_cost_S_hat"]
        with np.load(d / "bound.npz") as data:
            assert data["costs"].shape == (scale.n_bound, scale.m)
            np.testing.assert_allclose(data["costs"].mean(axis=0) @ data["p"], cert.emp_cost)
        ev = json.loads((d / "evaluation.json").read_text())
        for kind, s in ev["summary"].items():
            assert 0.0 <= s["ci_lo"] <= s["mean"] <= s["ci_hi"] <= 1.0, kind
            assert s["n"] == scale.n_test
        if variant == "funnels":  # c <= C for every environment and signal
            assert set(ev["rollout_cost_above_funnel_cost"].values()) == {0}
        # The report's pages: the posterior's most likely policy on test seeds, C as scored.
        index = json.loads((d / "scenes" / "scenes.json").read_text())
        assert index["policy"] == int(np.argmax(cert.p)) and index["scenes"]
        evaluator = PolicyCostFactory(HighwayScenario(), funnel_dir=str(out / "funnel_library"),
                                      funnels=variant == "funnels", K=scale.K)()  # fmt: skip
        with np.load(d / "bound.npz") as data:
            best = data["theta"][index["policy"]][None]
        for kind, scene in index["scenes"].items():
            assert (d / "scenes" / scene["file"]).stat().st_size == scene["bytes"] > 1e6
            assert scene["seed"] in set(plan.test.seeds().tolist())
            C = evaluator.costs(best, [scene["seed"]])[0, 0]
            assert scene["funnel_cost"] == pytest.approx(C)
            assert (C == 0) if kind == "success" else (C > 0)
            if variant == "funnels":
                assert max(scene["rollout_cost"].values()) <= C
    assert (
        "disturbance-free nominal cost"
        in Certificate.load(out / "nominal/certificate.json").guarantee
    )

    before = _outputs(out)
    second = command.main(argv)
    assert set(second["status"].values()) == {"skipped"}
    after = _outputs(out)
    changed = [p.name for p in before if after[p] != before[p]]
    assert set(changed) <= {"summary.json"}, changed
    assert len((out / "funnels" / "bound_log.jsonl").read_text().splitlines()) == 1

    with pytest.raises(ValueError, match="scale 'tiny'"):
        command.main(["--scale", "small", "--out", str(out), "--backend", "inprocess"])

    # diagrams/highway_episode.py watches the run: its page and its C for the shown seed.
    spec = importlib.util.spec_from_file_location(
        "highway_episode", DIAGRAMS / "highway_episode.py"
    )
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    shown = script.main(["--run", str(out), "--out", str(tmp_path / "ep"), "--failure", "--no-gif"])
    assert shown["html"].stat().st_size == shown["html_bytes"] > 1e6
    report = json.loads((out / "funnels" / "scenes" / "scenes.json").read_text())["scenes"]
    expected = report.get("failure", report.get("success"))  # the same first test seeds
    assert (shown["seed"], shown["funnel_cost"]) == (expected["seed"], expected["funnel_cost"])
    assert max(shown["rollout_cost"].values()) <= shown["funnel_cost"]
    with pytest.raises(FileNotFoundError, match="run the pipeline first"):
        script.main(["--run", str(tmp_path / "nothing"), "--out", str(tmp_path / "ep")])

    # tools/highway_gap.py on the run: seeds of its own, c <= C, and the collapsed (unsound)
    # funnel tests never cost more than the real one.
    spec = importlib.util.spec_from_file_location("highway_gap", TOOLS / "highway_gap.py")
    gap_tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gap_tool)
    gap = gap_tool.main(["--run", str(out), "--environments", "40", "--signals", "1"])
    for a in (plan.prior, plan.bound, plan.test):
        assert a.overlap(SeedRange(*gap["diagnostic_seeds"], "diagnostic")) is None
    assert gap["C"] >= gap["c_best"] and gap["gap_points"] == pytest.approx(
        100 * (gap["C"] - gap["c_best"])
    )
    assert all(s["C"] <= gap["C"] for s in gap["shares"].values())
    assert sum(gap["reasons"].values()) == gap["environments_with_gap"] == len(gap["cases"])
