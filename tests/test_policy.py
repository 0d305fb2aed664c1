"""Policy network: architecture, batched population evaluation, input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drake_funnels.learning.policy import (
    PolicyArchitecture,
    choose_primitive,
    num_parameters,
    scores,
    unflatten,
)


def _reference(arch: PolicyArchitecture, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """One policy through a plain nn.Sequential loaded with the flat weights."""
    act = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}[arch.activation]
    sizes = arch.layer_sizes
    layers: list[torch.nn.Module] = []
    for k in range(len(sizes) - 1):
        if k:
            layers.append(act())
        layers.append(torch.nn.Linear(sizes[k], sizes[k + 1]))
    net = torch.nn.Sequential(*layers).double()
    torch.nn.utils.vector_to_parameters(torch.from_numpy(theta), net.parameters())
    x = torch.from_numpy(obs) / torch.tensor(arch.position_scale, dtype=torch.float64).repeat(
        sizes[0] // 2
    )
    with torch.no_grad():
        return net(x).numpy()


def test_default_architecture_matches_paper():
    arch = PolicyArchitecture()
    assert len(arch.layer_sizes) - 1 == 4  # four fully connected layers
    assert arch.layer_sizes[0] == 10 and arch.layer_sizes[-1] == 3
    assert num_parameters(arch) == 1043
    assert num_parameters(arch) == sum(p.numel() for p in arch.to_module().parameters())


@pytest.mark.parametrize("activation", ["relu", "tanh", "elu"])
def test_batched_scores_equal_per_policy_sequential(activation):
    arch = PolicyArchitecture(activation=activation)
    rng = np.random.default_rng(0)
    q = num_parameters(arch)
    theta = rng.normal(0.0, 0.5, (5, q))
    obs = rng.normal(0.0, 30.0, (5, 7, 10))
    got = scores(theta, obs, arch)
    assert got.shape == (5, 7, 3)
    for i in range(5):
        np.testing.assert_allclose(
            got[i], _reference(arch, theta[i], obs[i]), rtol=1e-12, atol=1e-12
        )
    # Shared (B, 10) observations broadcast over the population.
    shared = scores(theta, obs[0], arch)
    for i in range(5):
        np.testing.assert_allclose(
            shared[i], _reference(arch, theta[i], obs[0]), rtol=1e-12, atol=1e-12
        )
    # A single (q,) policy gives (B, 3).
    np.testing.assert_allclose(scores(theta[2], obs[2], arch), got[2], rtol=1e-14, atol=1e-14)


def test_tensor_in_tensor_out_and_unflatten_views():
    arch = PolicyArchitecture()
    theta = torch.randn(3, num_parameters(arch), dtype=torch.float64)
    out = scores(theta, torch.zeros(4, 10, dtype=torch.float64), arch)
    assert isinstance(out, torch.Tensor) and out.shape == (3, 4, 3)
    layers = unflatten(theta, arch)
    assert [tuple(w.shape[1:]) for w, _ in layers] == [(21, 10), (19, 21), (17, 19), (3, 17)]
    w_last, b_last = layers[-1]
    assert b_last.shape == (3, 3) and w_last.shape == (3, 3, 17)
    # Views into theta, in the documented order: the last bias is the last 3 entries.
    torch.testing.assert_close(b_last, theta[:, -3:])


def test_bad_inputs_raise():
    arch = PolicyArchitecture()
    theta = np.zeros((2, num_parameters(arch)))
    with pytest.raises(ValueError, match="obs_dim=10"):
        scores(theta, np.zeros((4, 9)), arch)
    bad = np.zeros((4, 10))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match="obs contains NaN"):
        scores(theta, bad, arch)
    with pytest.raises(ValueError, match="q=1043"):
        scores(np.zeros((2, 1000)), np.zeros((4, 10)), arch)
    with pytest.raises(ValueError, match="P=2"):
        scores(theta, np.zeros((3, 4, 10)), arch)
    with pytest.raises(ValueError, match="activation"):
        PolicyArchitecture(activation="gelu")
    with pytest.raises(ValueError, match="position_scale"):
        PolicyArchitecture(position_scale=(50.0, 0.0))


def test_choose_primitive_respects_composability():
    s = np.array([[0.1, 0.9, 0.5], [2.0, 1.0, 3.0]])
    np.testing.assert_array_equal(choose_primitive(s), [1, 2])
    mask = np.array([[True, False, True], [False, False, False]])
    np.testing.assert_array_equal(choose_primitive(s, mask), [2, -1])
