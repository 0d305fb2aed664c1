"""Primitive-selection policy: a small MLP from observations to primitive scores.

The paper's highway policy (Sec. VI-A) maps the relative positions of the five nearest
vehicles to one score per motion primitive with 4 fully connected layers and 1,043
parameters. The default :class:`PolicyArchitecture` hits that count exactly::

    10 -> 21 -> 19 -> 17 -> 3      11*21 + 22*19 + 20*17 + 18*3 = 1043

A policy is a flat weight vector ``theta`` of length :func:`num_parameters`; the ES prior
and the PAC-Bayes posterior are distributions over such vectors. :func:`scores`
evaluates a whole *population* of policies at once with batched matrix products.

Flat layout (the same order as ``torch.nn.utils.parameters_to_vector`` on
``architecture.to_module()``): for each layer, the weight ``(out, in)`` row-major, then the
bias ``(out,)``.

Observation layout: ``[dx_1, dy_1, ..., dx_5, dy_5]`` in metres, vehicle ``i`` relative to
the ego vehicle (road frame, x along the road). Before the first layer each ``dx`` is divided
by ``position_scale[0]`` and each ``dy`` by ``position_scale[1]``; the scale is part of the
architecture, so a weight vector means the same policy wherever it is used. The default
``(50, 4)`` maps the highway sensor range (50 m) and one lane width (4 m) to 1.

Architectures. The learning layer sees a policy only through its architecture object
(:class:`Architecture`): ``obs_dim``, ``num_scores``, ``num_parameters()``, ``scores(theta,
obs)`` and ``to_module()``, a torch module on *raw* observations whose
``parameters_to_vector`` layout is the flat ``theta`` layout. :class:`PolicyArchitecture` is the
MLP above; ``learning.vision_policy.VisionPolicyArchitecture`` is the forest's depth-image
network. The module functions :func:`num_parameters` and :func:`scores` dispatch to the
architecture they are given.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch

_ACTIVATIONS = {
    "relu": torch.relu,
    "tanh": torch.tanh,
    "elu": torch.nn.functional.elu,
}


@runtime_checkable
class Architecture(Protocol):
    """What the learning layer needs of a policy architecture (module docstring)."""

    @property
    def obs_dim(self) -> int:
        """d, the length of one observation."""
        ...

    @property
    def num_scores(self) -> int:
        """J, one score per primitive (library order)."""
        ...

    def num_parameters(self) -> int:
        """q, the length of a flat weight vector."""
        ...

    def scores(self, theta, obs):
        """``(P, B, J)`` scores of policies ``theta`` (P, q) on ``obs`` (B, d) or (P, B, d)
        (``(B, J)`` for a single ``(q,)`` policy); numpy in, numpy out, tensor in, tensor
        out."""
        ...

    def to_module(self) -> torch.nn.Module:
        """One policy as a torch module on raw observations (B, d) -> (B, J), its
        ``parameters_to_vector`` layout the flat ``theta`` layout."""
        ...


@dataclass(frozen=True)
class PolicyArchitecture:
    """Fully connected policy shape.

    Attributes:
        layer_sizes: widths from input to output, e.g. ``(10, 21, 19, 17, 3)``; the number
            of fully connected layers is ``len(layer_sizes) - 1``.
        activation: hidden activation, one of ``"relu"``, ``"tanh"``, ``"elu"``; the output
            layer is linear (scores).
        position_scale: ``(sx, sy)`` in metres; observation entries alternate ``dx, dy`` and
            are divided by ``sx`` and ``sy`` respectively.
    """

    layer_sizes: tuple[int, ...] = (10, 21, 19, 17, 3)
    activation: str = "relu"
    position_scale: tuple[float, float] = field(default=(50.0, 4.0))

    def __post_init__(self) -> None:
        raw = tuple(self.layer_sizes)
        bad = [n for n in raw if isinstance(n, bool) or not isinstance(n, int | np.integer)]
        if bad:
            raise ValueError(f"layer_sizes must be integers, got {bad[0]!r} in {raw}")
        sizes = tuple(int(n) for n in raw)
        if len(sizes) < 2 or any(n < 1 for n in sizes):
            raise ValueError(f"layer_sizes must hold >= 2 positive widths, got {self.layer_sizes}")
        object.__setattr__(self, "layer_sizes", sizes)
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}"
            )
        scale = tuple(float(s) for s in self.position_scale)
        if len(scale) != 2 or not all(np.isfinite(s) and s > 0 for s in scale):
            raise ValueError(f"position_scale must be two positive numbers, got {scale}")
        object.__setattr__(self, "position_scale", scale)
        if sizes[0] % 2:
            raise ValueError(f"input width must be even (dx, dy pairs), got {sizes[0]}")

    @property
    def obs_dim(self) -> int:
        return self.layer_sizes[0]

    @property
    def num_scores(self) -> int:
        return self.layer_sizes[-1]

    @property
    def layer_shapes(self) -> list[tuple[int, int]]:
        """``(out, in)`` of each weight matrix."""
        return list(zip(self.layer_sizes[1:], self.layer_sizes[:-1], strict=True))

    def input_scale(self) -> np.ndarray:
        """Per-entry divisor of the observation, shape ``(obs_dim,)``, metres."""
        return np.tile(np.asarray(self.position_scale), self.obs_dim // 2)

    def num_parameters(self) -> int:
        """Length ``q`` of a flat weight vector (1043 for the default architecture)."""
        return sum(n_out * n_in + n_out for n_out, n_in in self.layer_shapes)

    def to_module(self) -> torch.nn.Sequential:
        """One policy as a ``torch.nn.Sequential`` on raw observations (metres): a fixed
        division by :meth:`input_scale` (a buffer, not a parameter), then the layers, with the
        flat parameter layout of ``theta``."""
        act = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}[self.activation]
        layers: list[torch.nn.Module] = [_Divide(self.input_scale())]
        for k, (n_out, n_in) in enumerate(self.layer_shapes):
            if k:
                layers.append(act())
            layers.append(torch.nn.Linear(n_in, n_out))
        return torch.nn.Sequential(*layers)

    def scores(self, theta, obs):
        """Primitive scores of a population of policies.

        Args:
            theta: ``(P, q)`` flat weights (or ``(q,)`` for a single policy).
            obs: ``(P, B, obs_dim)`` per-policy observations, or ``(B, obs_dim)`` shared by
                all policies; metres, layout ``[dx_1, dy_1, ...]``.

        Returns:
            ``(P, B, num_scores)`` (``(B, num_scores)`` for a single ``(q,)`` policy),
            computed in the floating dtype of ``theta``. A numpy ``theta`` gives a numpy
            array, a tensor gives a tensor.
        """
        return_numpy, th, single = population_theta(theta, self.num_parameters())
        layers = unflatten(th, self)
        x = population_obs(obs, self.obs_dim, th.shape[0], th.dtype)
        x = x / torch.as_tensor(self.input_scale(), dtype=th.dtype)
        act = _ACTIVATIONS[self.activation]
        for k, (w, b) in enumerate(layers):
            if k:
                x = act(x)
            # (P, B, in) @ (P, in, out) + (P, 1, out)
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if single:
            x = x[0]
        return x.detach().numpy() if return_numpy else x


class _Divide(torch.nn.Module):
    """``x / divisor`` with a fixed (buffer) divisor."""

    def __init__(self, divisor: np.ndarray):
        super().__init__()
        self.register_buffer("divisor", torch.as_tensor(np.asarray(divisor, dtype=float)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x / self.divisor


DEFAULT_ARCHITECTURE = PolicyArchitecture()


def num_parameters(arch: Architecture = DEFAULT_ARCHITECTURE) -> int:
    """Length ``q`` of a flat weight vector of ``arch`` (1043 for the default MLP)."""
    return arch.num_parameters()


def finite_tensor(x, name: str) -> torch.Tensor:
    """``x`` as a floating tensor (integers become float64); raises naming the first NaN or
    inf entry of ``name``."""
    t = torch.as_tensor(x)
    if not torch.is_floating_point(t):
        t = t.to(torch.float64)
    # One pass without temporaries (NaN propagates through min and max); the mask only on failure.
    if t.numel() and not all(torch.isfinite(v) for v in torch.aminmax(t)):
        index = tuple(int(i) for i in torch.nonzero(~torch.isfinite(t))[0])
        raise ValueError(
            f"{name} contains NaN or inf entries: {name}{list(index)} = {float(t[index])!r}"
        )
    return t


def check_theta_shape(t: torch.Tensor, q: int) -> None:
    """Raises unless ``t`` has shape ``(q,)`` or ``(P, q)``."""
    if t.ndim not in (1, 2) or t.shape[-1] != q:
        raise ValueError(f"theta must have shape (q,) or (P, q) with q={q}, got {tuple(t.shape)}")


def population_theta(theta, q: int) -> tuple[bool, torch.Tensor, bool]:
    """``(return_numpy, theta (P, q) tensor, single)`` of weights ``theta`` ((q,) or (P, q),
    numpy or torch), checked finite and of width ``q``: what every architecture's ``scores``
    starts with."""
    return_numpy = not isinstance(theta, torch.Tensor)
    th = finite_tensor(theta, "theta")
    check_theta_shape(th, q)
    single = th.ndim == 1
    return return_numpy, (th[None] if single else th), single


def population_obs(
    obs, obs_dim: int, num_pol: int, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Observations ``(B, obs_dim)`` (shared) or ``(P, B, obs_dim)`` as a finite ``(P, B,
    obs_dim)`` tensor (a shared one expanded, not copied), converted to ``dtype`` unless it
    is None; raises naming the shape."""
    x = finite_tensor(obs, "obs")
    x = x if dtype is None else x.to(dtype)
    if x.shape[-1:] != (obs_dim,):
        raise ValueError(
            f"obs must have last dimension obs_dim={obs_dim}, got shape {tuple(x.shape)}"
        )
    if x.ndim == 2:
        return x.expand(num_pol, *x.shape)
    if x.ndim != 3 or x.shape[0] != num_pol:
        raise ValueError(
            f"obs must have shape (B, {obs_dim}) or (P={num_pol}, B, {obs_dim}), "
            f"got {tuple(x.shape)}"
        )
    return x


def unflatten(
    theta, arch: PolicyArchitecture = DEFAULT_ARCHITECTURE
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Split flat MLP weights into ``[(W, b), ...]`` per layer (views, no copy).

    Args:
        theta: ``(q,)`` or ``(P, q)`` array or tensor.

    Returns:
        For each layer ``W`` of shape ``(..., out, in)`` and ``b`` of shape ``(..., out)``,
        where ``...`` is ``()`` or ``(P,)`` as in ``theta``.
    """
    t = finite_tensor(theta, "theta")
    check_theta_shape(t, arch.num_parameters())
    lead = t.shape[:-1]
    out, offset = [], 0
    for n_out, n_in in arch.layer_shapes:
        w = t[..., offset : offset + n_out * n_in].reshape(*lead, n_out, n_in)
        offset += n_out * n_in
        b = t[..., offset : offset + n_out]
        offset += n_out
        out.append((w, b))
    return out


def scores(theta, obs, arch: Architecture = DEFAULT_ARCHITECTURE):
    """Primitive scores of a population of policies: ``arch.scores(theta, obs)``.

    Args:
        theta: ``(P, q)`` flat weights (or ``(q,)`` for a single policy).
        obs: ``(P, B, arch.obs_dim)`` per-policy observations, or ``(B, arch.obs_dim)``
            shared by all policies (the default MLP: metres, layout ``[dx_1, dy_1, ...]``).

    Returns:
        ``(P, B, arch.num_scores)`` (``(B, num_scores)`` for a single ``(q,)`` policy); numpy
        for a numpy ``theta``, a tensor for a tensor.
    """
    return arch.scores(theta, obs)


def choose_primitive(score: np.ndarray, composable: np.ndarray | None = None) -> np.ndarray:
    """Index of the highest-scoring composable primitive (paper Sec. IV-A).

    Args:
        score: ``(..., J)`` scores.
        composable: ``(..., J)`` boolean mask of primitives whose inlet contains the current
            outlet; ``None`` means all are composable.

    Returns:
        ``(...)`` integer indices, ``-1`` where no primitive is composable. Ties go to the
        lowest index.
    """
    s = np.asarray(score, dtype=float)
    if s.ndim < 1 or s.shape[-1] < 1:
        raise ValueError(f"score must have shape (..., J) with J >= 1, got {s.shape}")
    if not np.all(np.isfinite(s)):
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(s))[0])
        raise ValueError(f"score must be finite, got score{list(index)} = {float(s[index])!r}")
    if composable is None:
        return np.argmax(s, axis=-1)
    mask = np.asarray(composable, dtype=bool)
    if mask.shape != s.shape:
        raise ValueError(f"composable shape {mask.shape} does not match score shape {s.shape}")
    idx = np.argmax(np.where(mask, s, -np.inf), axis=-1)
    return np.where(mask.any(axis=-1), idx, -1)
