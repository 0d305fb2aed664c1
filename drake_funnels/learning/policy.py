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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

_ACTIVATIONS = {
    "relu": torch.relu,
    "tanh": torch.tanh,
    "elu": torch.nn.functional.elu,
}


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

    def to_module(self) -> torch.nn.Sequential:
        """An (unscaled-input) ``torch.nn.Sequential`` with the same flat parameter layout."""
        act = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}[self.activation]
        layers: list[torch.nn.Module] = []
        for k, (n_out, n_in) in enumerate(self.layer_shapes):
            if k:
                layers.append(act())
            layers.append(torch.nn.Linear(n_in, n_out))
        return torch.nn.Sequential(*layers)


DEFAULT_ARCHITECTURE = PolicyArchitecture()


def num_parameters(arch: PolicyArchitecture = DEFAULT_ARCHITECTURE) -> int:
    """Length ``q`` of a flat weight vector (1043 for the default architecture)."""
    return sum(n_out * n_in + n_out for n_out, n_in in arch.layer_shapes)


def _as_tensor(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(x)
    if not torch.is_floating_point(t):
        t = t.to(torch.float64)
    if not torch.isfinite(t).all():
        index = tuple(int(i) for i in torch.nonzero(~torch.isfinite(t))[0])
        raise ValueError(
            f"{name} contains NaN or inf entries: {name}{list(index)} = {float(t[index])!r}"
        )
    return t


def _check_theta_shape(t: torch.Tensor, arch: PolicyArchitecture) -> None:
    q = num_parameters(arch)
    if t.ndim not in (1, 2) or t.shape[-1] != q:
        raise ValueError(f"theta must have shape (q,) or (P, q) with q={q}, got {tuple(t.shape)}")


def unflatten(
    theta, arch: PolicyArchitecture = DEFAULT_ARCHITECTURE
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Split flat weights into ``[(W, b), ...]`` per layer (views, no copy).

    Args:
        theta: ``(q,)`` or ``(P, q)`` array or tensor.

    Returns:
        For each layer ``W`` of shape ``(..., out, in)`` and ``b`` of shape ``(..., out)``,
        where ``...`` is ``()`` or ``(P,)`` as in ``theta``.
    """
    t = _as_tensor(theta, "theta")
    _check_theta_shape(t, arch)
    lead = t.shape[:-1]
    out, offset = [], 0
    for n_out, n_in in arch.layer_shapes:
        w = t[..., offset : offset + n_out * n_in].reshape(*lead, n_out, n_in)
        offset += n_out * n_in
        b = t[..., offset : offset + n_out]
        offset += n_out
        out.append((w, b))
    return out


def scores(theta, obs, arch: PolicyArchitecture = DEFAULT_ARCHITECTURE):
    """Primitive scores of a population of policies.

    Args:
        theta: ``(P, q)`` flat weights (or ``(q,)`` for a single policy).
        obs: ``(P, B, obs_dim)`` per-policy observations, or ``(B, obs_dim)`` shared by all
            policies; metres, layout ``[dx_1, dy_1, ...]``.

    Returns:
        ``(P, B, num_scores)`` (``(B, num_scores)`` for a single ``(q,)`` policy), computed in
        the floating dtype of ``theta``. A numpy ``theta`` gives a numpy array, a tensor gives
        a tensor.
    """
    return_numpy = not isinstance(theta, torch.Tensor)
    th = _as_tensor(theta, "theta")
    _check_theta_shape(th, arch)
    single = th.ndim == 1
    if single:
        th = th[None]
    layers = unflatten(th, arch)
    x = _as_tensor(obs, "obs").to(th.dtype)
    if x.shape[-1:] != (arch.obs_dim,):
        raise ValueError(
            f"obs must have last dimension obs_dim={arch.obs_dim}, got shape {tuple(x.shape)}"
        )
    num_pol = th.shape[0]
    if x.ndim == 2:
        x = x.expand(num_pol, *x.shape)
    elif x.ndim != 3 or x.shape[0] != num_pol:
        raise ValueError(
            f"obs must have shape (B, {arch.obs_dim}) or (P={num_pol}, B, {arch.obs_dim}), "
            f"got {tuple(x.shape)}"
        )
    x = x / torch.as_tensor(arch.input_scale(), dtype=th.dtype)
    act = _ACTIVATIONS[arch.activation]
    for k, (w, b) in enumerate(layers):
        if k:
            x = act(x)
        # (P, B, in) @ (P, in, out) + (P, 1, out)
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
    if single:
        x = x[0]
    return x.detach().numpy() if return_numpy else x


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
