"""The forest drone's depth-image policy (drake_funnels.learning.vision_policy) and the
architecture interface of drake_funnels.learning.policy.

Budget: < 40 s.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from drake_funnels.learning import expert, policy, vision_policy
from drake_funnels.learning.vision_policy import VisionPolicyArchitecture
from drake_funnels.robots import drone

ARCH = VisionPolicyArchitecture()


def _module_scores(arch, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """One policy through ``arch.to_module()`` loaded with the flat weights."""
    net = arch.to_module().double()
    torch.nn.utils.vector_to_parameters(torch.from_numpy(theta), net.parameters())
    with torch.no_grad():
        return net(torch.from_numpy(obs)).numpy()


def _random_theta(num: int, seed: int) -> np.ndarray:
    """Flat weights of ``num`` torch-initialised networks, perturbed."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(num):
        flat = torch.nn.utils.parameters_to_vector(ARCH.to_module().double().parameters())
        out.append(flat.detach().numpy() + rng.normal(0.0, 0.05, flat.numel()))
    return np.stack(out)


def _pinhole_depth(cylinders) -> np.ndarray:
    """(2500,) normalised depth image of vertical cylinders ``(x, y, r)`` (centres relative to
    the camera, m) seen by a level 130-degree pinhole camera looking along +y, column u's ray
    through ``(u + 0.5 - 24.5) / f`` along +x (the forest camera's convention: column 24 on the
    axis), depth range 10 m; every row sees the same (infinite cylinders)."""
    size, max_range = ARCH.image_size, 10.0
    focal = 0.5 * size / np.tan(np.radians(65.0))
    a = (np.arange(size) + 0.5 - (0.5 * size - 0.5)) / focal  # ray (a, 1) in (x, y)
    depth = np.full(size, np.inf)
    for cx, cy, r in cylinders:
        # |t (a, 1) - c|^2 = r^2 for the forward distance t (camera z = world y).
        qa, qb, qc = a**2 + 1.0, -2.0 * (a * cx + cy), cx**2 + cy**2 - r**2
        disc = qb**2 - 4.0 * qa * qc
        t = np.where(disc >= 0, (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa), np.inf)
        depth = np.minimum(depth, t)
    return np.tile(np.clip(depth / max_range, 0.0, 1.0), (size, 1)).ravel()


def test_parameter_count_and_layout():
    assert ARCH.num_parameters() == 13_475
    assert policy.num_parameters(ARCH) == 13_475
    net = ARCH.to_module()
    assert sum(p.numel() for p in net.parameters()) == 13_475
    assert [tuple(p.shape) for p in net.parameters()] == [
        (2, 1, 4, 4), (2,), (1, 2, 2, 2), (1,), (25, 529), (25,), (7, 25), (7,)
    ]  # fmt: skip
    assert ARCH.obs_dim == 2500 and ARCH.num_scores == 7
    assert pickle.loads(pickle.dumps(ARCH)) == ARCH  # cost factories travel to workers
    for arch in (ARCH, policy.DEFAULT_ARCHITECTURE):
        assert isinstance(arch, policy.Architecture)
    # unflatten's views follow the module's parameter order: the last bias is the last 7.
    theta = torch.arange(13_475, dtype=torch.float64)
    parts = ARCH.unflatten(theta)
    assert [tuple(p.shape) for p in parts] == [tuple(p.shape) for p in net.parameters()]
    torch.testing.assert_close(parts[-1], theta[-7:])


def test_population_scores_equal_per_policy_module(monkeypatch):
    """Grouped evaluation of P policies equals each policy's module, per-policy and shared
    images, over several chunks (a chunk of 4 images per policy, 37 images)."""
    monkeypatch.setattr(vision_policy, "CHUNK_PAIRS", 12)
    P, B = 3, 37
    rng = np.random.default_rng(0)
    theta = _random_theta(P, seed=1)
    obs = rng.uniform(0.0, 1.0, (P, B, ARCH.obs_dim))
    got = policy.scores(theta, obs, ARCH)
    assert isinstance(got, np.ndarray) and got.shape == (P, B, 7) and got.dtype == np.float64
    shared = policy.scores(theta, obs[1], ARCH)
    for p in range(P):
        np.testing.assert_allclose(got[p], _module_scores(ARCH, theta[p], obs[p]), atol=1e-10)
        np.testing.assert_allclose(shared[p], _module_scores(ARCH, theta[p], obs[1]), atol=1e-10)
    # The depth score matters: scores differ between the policies and between the images.
    assert np.ptp(got, axis=0).min() > 1e-3 and np.ptp(got, axis=1).min() > 1e-3
    # float32 images are converted chunk by chunk to theta's float64.
    np.testing.assert_array_equal(
        policy.scores(theta, obs.astype(np.float32), ARCH),
        policy.scores(theta, obs.astype(np.float32).astype(np.float64), ARCH),
    )
    # A single (q,) policy gives (B, J); a tensor theta gives a tensor.
    np.testing.assert_allclose(policy.scores(theta[2], obs[2], ARCH), got[2], atol=1e-12)
    out = ARCH.scores(torch.from_numpy(theta), torch.from_numpy(obs))
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), got, atol=1e-12)


def test_depth_score_prefers_the_free_side():
    """With a zero network the score is the fixed depth score: two trees ahead, left of the
    flight line (x < 0), darken the left and centre columns, so the chosen primitive turns
    right (positive lateral offset, drone library order); the mirrored scene turns left."""
    offsets = np.array([p.end_displacement[0] for p in drone.primitive_library()])
    assert len(offsets) == ARCH.num_scores
    theta = np.zeros(ARCH.num_parameters())
    trees = [(-0.6, 1.2, 0.3), (-0.1, 1.8, 0.3)]
    left = _pinhole_depth(trees)
    right = _pinhole_depth([(-x, y, r) for x, y, r in trees])
    s = policy.scores(theta, np.stack([left, right]), ARCH)  # (2, 7)
    leftmost, rightmost = np.argmin(offsets), np.argmax(offsets)
    assert s[0, rightmost] > s[0, leftmost] and s[1, leftmost] > s[1, rightmost]
    choice = policy.choose_primitive(s)
    assert offsets[choice[0]] > 0 and offsets[choice[1]] < 0
    np.testing.assert_allclose(s[0], s[1][::-1], atol=1e-12)  # mirror image, mirror scores
    # The band means: a uniform image scores depth * gain for every primitive.
    gain2 = VisionPolicyArchitecture(depth_score_gain=2.0)
    np.testing.assert_allclose(gain2.scores(theta, np.full((1, 2500), 0.25)), 0.5, atol=1e-15)
    # Without the fixed score a zero network scores 0.
    off = VisionPolicyArchitecture(depth_score_gain=0.0)
    assert not off.scores(theta, left[None]).any()
    assert np.ptp(s) > 0.5  # not vacuous: the trees are in the bands


def test_bad_inputs_raise():
    theta = np.zeros((2, ARCH.num_parameters()))
    with pytest.raises(ValueError, match=r"obs_dim=2500, got shape \(4, 2499\)"):
        ARCH.scores(theta, np.zeros((4, 2499)))
    with pytest.raises(ValueError, match=r"obs_dim=2500, got shape \(4, 49, 50\)"):
        ARCH.scores(theta, np.zeros((4, 49, 50)))
    with pytest.raises(ValueError, match=r"P=2, B, 2500\), got \(3, 4, 2500\)"):
        ARCH.scores(theta, np.zeros((3, 4, 2500)))
    bad = np.full((4, 2500), 0.5)
    bad[2, 17] = np.nan
    with pytest.raises(ValueError, match=r"obs contains NaN or inf entries: obs\[2, 17\] = nan"):
        ARCH.scores(theta, bad)
    bad[2, 17] = 1.5
    with pytest.raises(ValueError, match=r"depth images must lie in \[0, 1\], got obs\[2, 17\]"):
        ARCH.scores(theta, bad)
    with pytest.raises(ValueError, match=r"q=13475, got \(2, 1043\)"):
        ARCH.scores(np.zeros((2, 1043)), np.zeros((4, 2500)))
    nan_theta = theta.copy()
    nan_theta[1, 5] = np.nan
    with pytest.raises(ValueError, match=r"theta contains NaN or inf entries: theta\[1, 5\]"):
        ARCH.scores(nan_theta, np.zeros((4, 2500)))
    net = ARCH.to_module().double()
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 2500\).*got \(4, 50, 50\)"):
        net(torch.zeros(4, 50, 50, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"depth images must lie in \[0, 1\], got obs\[0, 0\]"):
        net(torch.full((1, 2500), np.nan, dtype=torch.float64))
    with pytest.raises(ValueError, match="21 columns: not num_scores=5 equal bands"):
        VisionPolicyArchitecture(num_scores=5)
    with pytest.raises(ValueError, match=r"depth_score_rows must be .*<= 50, got \(9, 51\)"):
        VisionPolicyArchitecture(depth_score_rows=(9, 51))
    with pytest.raises(ValueError, match="depth_score_gain must be finite"):
        VisionPolicyArchitecture(depth_score_gain=np.inf)
    with pytest.raises(ValueError, match="image_size must be an integer >= 6"):
        VisionPolicyArchitecture(image_size=4)


def _stripe_images(rng, num: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy far images, each with a near vertical stripe over one depth band; the label is
    that band (the fixed depth score alone ranks it last)."""
    band = rng.integers(0, 7, num)
    images = rng.uniform(0.7, 1.0, (num, 50, 50))
    c0, c1 = ARCH.depth_score_columns
    width = (c1 - c0) // 7
    for i, k in enumerate(band):
        images[i, :, c0 + width * k : c0 + width * (k + 1)] = rng.uniform(0.05, 0.2)
    return images.reshape(num, 2500), np.eye(7, dtype=bool)[band]


def test_clone_vision_policy_learns_stripe_position():
    rng = np.random.default_rng(3)
    obs, optimal = _stripe_images(rng, 700)
    config = expert.CloneConfig(epochs=25, batch_size=100, learning_rate=1e-2, seed=0)
    theta, stats = expert.behaviour_clone(obs, optimal, ARCH, config, progress=False)
    assert theta.shape == (13_475,) and stats["num_states"] == 700
    # The fixed score avoids the stripe: before training the choice is almost never optimal.
    zero = policy.choose_primitive(ARCH.scores(np.zeros(13_475), obs))
    assert optimal[np.arange(700), zero].mean() < 0.05
    assert stats["optimal_choice_rate"] > 0.8  # chance: 1/7
    held_obs, held_optimal = _stripe_images(rng, 300)
    choice = policy.choose_primitive(policy.scores(theta, held_obs, ARCH))
    assert held_optimal[np.arange(300), choice].mean() > 0.7


def test_mlp_module_takes_raw_observations_and_clone_is_unchanged():
    """The MLP's module divides by input_scale itself; cloning through it gives bitwise the
    weights of a plain Linear stack trained on pre-scaled observations (the same seed, Adam,
    minibatch order and loss)."""
    arch = policy.PolicyArchitecture(activation="tanh")
    rng = np.random.default_rng(4)
    obs = rng.uniform(-50, 50, (300, 10))
    optimal = np.stack([obs[:, 1] > 2, obs[:, 1] <= 2, obs[:, 0] < -30], axis=1)
    theta = rng.normal(0.0, 0.3, (2, arch.num_parameters()))
    for p in range(2):
        np.testing.assert_allclose(
            _module_scores(arch, theta[p], obs), policy.scores(theta[p], obs, arch), atol=1e-12
        )
    config = expert.CloneConfig(epochs=3, batch_size=64, learning_rate=1e-2, seed=5)
    cloned, _ = expert.behaviour_clone(obs, optimal, arch, config, progress=False)

    gen = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    layers: list[torch.nn.Module] = []
    for k, (n_out, n_in) in enumerate(arch.layer_shapes):
        layers += [torch.nn.Tanh()] if k else []
        layers.append(torch.nn.Linear(n_in, n_out))
    net = torch.nn.Sequential(*layers).double()
    xs, ms = torch.as_tensor(obs / arch.input_scale()), torch.as_tensor(optimal)
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    for _ in range(config.epochs):
        order = torch.randperm(len(xs), generator=gen)
        for s in range(0, len(xs), config.batch_size):
            idx = order[s : s + config.batch_size]
            opt.zero_grad()
            logp = torch.log_softmax(net(xs[idx]), dim=-1)
            (-torch.logsumexp(torch.where(ms[idx], logp, -torch.inf), dim=-1).mean()).backward()
            opt.step()
    reference = torch.nn.utils.parameters_to_vector(net.parameters()).detach().numpy()
    np.testing.assert_array_equal(cloned, reference)
