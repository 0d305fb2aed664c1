"""Your own system's funnel: a damped pendulum with feedback, verified against Simulator.

    .venv/bin/python examples/pendulum_funnel.py --out out/pendulum

The closed loop is one ``TemplateSystem`` with input port "w" (a torque disturbance per unit
inertia, |w| <= 0.5 rad/s^2) and output port "x" = (theta [rad], theta' [rad/s]); the feedback
``u = -k_p theta - k_d theta'`` pulls it to the hanging equilibrium from theta = 1 rad. The
funnel holds every state reachable from the inlet box under every such disturbance; the
verification then simulates the Diagram under random, bang-bang and adversarial disturbances
and counts the states that leave it (there must be none). It writes ``pendulum_funnel.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pydrake.math import sin
from pydrake.systems.framework import LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_funnels.funnels import from_diagram, interval, verify


@TemplateSystem.define("DampedPendulum_")
def DampedPendulum_(T):
    class Impl(LeafSystem_[T]):
        """theta'' = -(g / l) sin(theta) - b theta' - k_p theta - k_d theta' + w."""

        def _construct(self, converter=None):
            LeafSystem_[T].__init__(self, converter)
            self.DeclareVectorInputPort("w", 1)
            self.DeclareStateOutputPort("x", self.DeclareContinuousState(2))

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, converter=converter)

        def DoCalcTimeDerivatives(self, context, derivatives):
            theta, rate = context.get_continuous_state_vector().CopyToVector()
            w = self.get_input_port(0).Eval(context)[0]
            u = -2.0 * theta - 1.0 * rate  # the feedback, k_p = 2, k_d = 1
            accel = -9.81 * sin(theta) - 0.1 * rate + u + w
            derivatives.get_mutable_vector().SetFromVector([rate, accel])

    return Impl


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/pendulum"))
    parser.add_argument("--rollouts", type=int, default=256, help="random and bang-bang each")
    args = parser.parse_args(argv)

    # The user's lines: a closed loop, a box, an inlet, a horizon.
    pendulum = DampedPendulum_[None]()
    problem = from_diagram.funnel_problem(
        pendulum, disturbance=[0.5], inlet=[0.02, 0.02], x0=[1.0, 0.0], duration=2.0
    )
    funnel = interval.compute_interval_funnel(problem)
    report = verify.verify_problem(
        problem,
        funnel,
        verify.VerificationConfig(num_uniform=args.rollouts, num_bang_bang=args.rollouts),
    )

    print(
        f"funnel: {len(funnel.times) - 1} steps of {funnel.times[1]:.4g} s, largest half "
        f"widths {funnel.half_widths().max(axis=0).round(4).tolist()} (theta [rad], rate [rad/s])"
    )
    print(report.summary())
    plot(funnel, args.out / "pendulum_funnel.png")
    return 0 if report.total_escapes == 0 else 1


def plot(funnel, path: Path) -> Path:
    """The funnel's boxes of theta over time around the nominal."""
    import matplotlib  # plotting only; the funnel itself needs no matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3))
    t = funnel.times
    ax.fill_between(
        t[:-1],
        funnel.interval_lo[:, 0],
        funnel.interval_hi[:, 0],
        step="post",
        alpha=0.3,
        label="funnel",
    )
    ax.plot(t, funnel.nominal[:, 0], lw=1, label="nominal")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("theta [rad]")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    raise SystemExit(main())
