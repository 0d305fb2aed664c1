"""Primitive-selection policy on a depth image: the forest drone's network.

The base paper's code (Veer et al. 2020, ``irom-lab/PAC-Vision-Planning``,
``policy/quad_policy.py``) scores 25 primitives from a 50 x 50 depth image with a small
convolutional network plus a fixed depth score. :class:`VisionPolicyArchitecture` is that network
for the seven lateral turns of ``robots.drone``::

    image (1, 50, 50) -> Conv2d(1, 2, k=4, s=2) -> ELU -> (2, 24, 24)
                      -> Conv2d(2, 1, k=2, s=1) -> ELU -> (1, 23, 23) -> flatten (529)
                      -> Linear(529, 25) -> ELU -> Linear(25, 7)    13,475 parameters

The base code's last layer is ``1e3 * tanh(Linear(25, 25))``; here it is linear, as the highway
MLP's, so ES and behaviour cloning see unsaturated scores.

Observation: a depth image in [0, 1] (0 at the camera, 1 at or beyond the depth range: the
forest camera's normalisation), flattened row-major to ``image_size**2`` entries; row 0 is the
image's top and column 0 its left. The camera looks along the flight direction +y with the image
x axis (columns, left to right) along world +x, the drone's right (Drake's camera convention:
+X right, +Y down, +Z along the view).

Fixed depth score. The base code adds to the network's scores a score nobody learns (its
``Filter``, weights set to one): the mean depth over each 5 x 5 patch of the centre crop
``[9:34, 13:38]``, one patch per primitive on its 5 x 5 grid of directions, so the free direction
gains. The analogue for seven lateral turns: the rows ``depth_score_rows`` (the base code's
``9:34``) and the columns ``depth_score_columns`` split into seven equal bands, band j (left to
right) the score of primitive j. The primitives are in library order, most negative lateral
offset (x, the drone's left) first, and column 0 is the drone's left, so band j lies on the side
of primitive j's turn: an obstacle near on the left lowers the left turns' scores. Equal bands
add the same score to every primitive for an image that does not change along the columns (the
ground and the ceiling of a level camera). The default columns ``14:35`` (21 columns, 3 per
band) are centred on column 24, the optical axis of the forest camera
(``scenarios.forest.camera``: principal point 24.5 with pixel rays through ``u + 0.5``), so a
scene symmetric about the flight direction scores the turns symmetrically; with its 130-degree
field of view (focal length 11.7 px) the band centres, 3 px apart, lie within 2 px of the
columns of the turns' end points 1 m ahead (2.3 px apart), and the span is the nearest to the
base code's 25-column crop. The score is ``depth_score_gain * mean depth`` of the band, added to
the network's score; its default 1.0 is the base code's unit weight. The gain is a design
choice, made (if it is tuned at all) on the prior's environments S_hat only, never on the
bound's S.

Flat layout (``torch.nn.utils.parameters_to_vector`` of
:meth:`VisionPolicyArchitecture.to_module`; :meth:`VisionPolicyArchitecture.unflatten`): conv1
weight (2, 1, 4, 4), conv1 bias (2,), conv2 weight (1, 2, 2, 2), conv2 bias (1,), fc1 weight
(hidden, 529) row-major, fc1 bias, fc2 weight (num_scores, hidden), fc2 bias.

Population evaluation (:meth:`VisionPolicyArchitecture.scores`): P policies on B images at once;
the images of all policies are the channels of one grouped convolution (``groups=P``, one
ungrouped convolution with 2P output channels where the images are shared), the fully connected
layers batched matrix products; images go through in chunks of :data:`CHUNK_PAIRS` image-policy
pairs to bound memory. float64 for a float64 (or numpy) theta.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from drake_funnels.checks import check_int, check_real, is_int
from drake_funnels.learning.policy import check_theta_shape, population_obs, population_theta

#: Conv layers of the base code: (out channels, in channels, kernel, stride).
CONV1 = (2, 1, 4, 2)
CONV2 = (1, 2, 2, 1)

#: Image-policy pairs evaluated at once by :meth:`VisionPolicyArchitecture.scores` (bounds the
#: memory of the intermediate feature maps, ~2 x 24 x 24 x 8 bytes per pair: 9 MB; larger
#: chunks measured slower on one thread).
CHUNK_PAIRS = 1000


def _check_range(name: str, value, limit: int) -> tuple[int, int]:
    """``value`` as ``(start, stop)`` integers with ``0 <= start < stop <= limit``."""
    items = tuple(value) if isinstance(value, tuple | list) else ()
    ok = len(items) == 2 and all(is_int(v) for v in items)
    if not (ok and 0 <= items[0] < items[1] <= limit):
        raise ValueError(
            f"{name} must be integers (start, stop) with 0 <= start < stop <= {limit}, "
            f"got {value!r}"
        )
    return int(items[0]), int(items[1])


@dataclass(frozen=True)
class VisionPolicyArchitecture:
    """The depth-image policy network (module docstring).

    Attributes:
        image_size: the image is ``image_size x image_size`` pixels (the base code's 50).
        hidden: width of the hidden fully connected layer (the base code's 25).
        num_scores: J, one score per primitive (the drone's seven turns).
        depth_score_gain: weight of the fixed depth score (module docstring); 0 turns it off.
        depth_score_rows: ``(start, stop)`` image rows the depth score averages over.
        depth_score_columns: ``(start, stop)`` image columns, split into ``num_scores`` equal
            bands, left to right in primitive order.
    """

    image_size: int = 50
    hidden: int = 25
    num_scores: int = 7
    depth_score_gain: float = 1.0
    depth_score_rows: tuple[int, int] = (9, 34)
    depth_score_columns: tuple[int, int] = (14, 35)

    def __post_init__(self) -> None:
        for name, minimum in (("image_size", 6), ("hidden", 1), ("num_scores", 1)):
            value = check_int(f"VisionPolicyArchitecture.{name}", getattr(self, name), minimum)
            object.__setattr__(self, name, value)
        gain = check_real("VisionPolicyArchitecture.depth_score_gain", self.depth_score_gain)
        if not np.isfinite(gain):
            raise ValueError(f"VisionPolicyArchitecture.depth_score_gain must be finite: {gain}")
        object.__setattr__(self, "depth_score_gain", gain)
        for name in ("depth_score_rows", "depth_score_columns"):
            label = f"VisionPolicyArchitecture.{name}"
            value = _check_range(label, getattr(self, name), self.image_size)
            object.__setattr__(self, name, value)
        lo, hi = self.depth_score_columns
        if (hi - lo) % self.num_scores:
            raise ValueError(
                f"VisionPolicyArchitecture.depth_score_columns {self.depth_score_columns} span "
                f"{hi - lo} columns: not num_scores={self.num_scores} equal bands"
            )

    @property
    def obs_dim(self) -> int:
        """``image_size**2``."""
        return self.image_size**2

    @property
    def feature_size(self) -> int:
        """Side of the second conv layer's output (23 for a 50-pixel image)."""
        return (self.image_size - CONV1[2]) // CONV1[3] + 1 - CONV2[2] + 1

    @property
    def parameter_shapes(self) -> list[tuple[int, ...]]:
        """Shapes of the parameters in flat layout order (module docstring)."""
        (c1, i1, k1, _), (c2, i2, k2, _) = CONV1, CONV2
        n, h, j = self.feature_size**2, self.hidden, self.num_scores
        return [(c1, i1, k1, k1), (c1,), (c2, i2, k2, k2), (c2,), (h, n), (h,), (j, h), (j,)]

    def num_parameters(self) -> int:
        """Length ``q`` of a flat weight vector (13,475 for the default)."""
        return sum(int(np.prod(s)) for s in self.parameter_shapes)

    def unflatten(self, theta: torch.Tensor) -> list[torch.Tensor]:
        """Views of ``theta`` (..., q) as the parameters, shapes ``(..., *parameter_shapes)``."""
        check_theta_shape(theta, self.num_parameters())
        lead, out, offset = theta.shape[:-1], [], 0
        for shape in self.parameter_shapes:
            size = int(np.prod(shape))
            out.append(theta[..., offset : offset + size].reshape(*lead, *shape))
            offset += size
        return out

    def depth_scores(self, images: torch.Tensor) -> torch.Tensor:
        """The fixed score ``(..., J)`` of depth images ``(..., image_size, image_size)``:
        ``depth_score_gain`` times the mean depth of each column band (module docstring)."""
        (r0, r1), (c0, c1) = self.depth_score_rows, self.depth_score_columns
        j = self.num_scores
        crop = images[..., r0:r1, c0:c1]
        bands = crop.reshape(*crop.shape[:-1], j, (c1 - c0) // j)
        return self.depth_score_gain * bands.mean(dim=(-3, -1))

    def to_module(self) -> VisionPolicyModule:
        """One policy as a torch module on raw flattened images (B, obs_dim) -> (B, J)."""
        return VisionPolicyModule(self)

    def scores(self, theta, obs):
        """Primitive scores of a population of policies.

        Args:
            theta: ``(P, q)`` flat weights (or ``(q,)`` for a single policy).
            obs: ``(P, B, obs_dim)`` per-policy depth images, or ``(B, obs_dim)`` shared by all
                policies; flattened row-major, values in [0, 1] (module docstring).

        Returns:
            ``(P, B, num_scores)`` (``(B, num_scores)`` for a single ``(q,)`` policy), computed
            in the floating dtype of ``theta``. A numpy ``theta`` gives a numpy array, a tensor
            gives a tensor.
        """
        return_numpy, th, single = population_theta(theta, self.num_parameters())
        num_pol = th.shape[0]
        shared = (obs.ndim if hasattr(obs, "ndim") else np.ndim(obs)) == 2
        x = population_obs(obs, self.obs_dim, num_pol)  # converted to th.dtype per chunk
        check_depth_range(x[0] if shared else x)
        w1, b1, w2, b2, fw1, fb1, fw2, fb2 = self.unflatten(th)
        s, n = self.image_size, self.feature_size
        # Policy p's filters are output channels p * out .. (p + 1) * out - 1.
        conv1_w = w1.reshape(num_pol * CONV1[0], *w1.shape[2:])
        conv2_w = w2.reshape(num_pol * CONV2[0], *w2.shape[2:])
        num_obs = x.shape[1]
        out = torch.empty(num_pol, num_obs, self.num_scores, dtype=th.dtype)
        chunk = max(1, CHUNK_PAIRS // num_pol)
        for start in range(0, num_obs, chunk):
            stop = min(start + chunk, num_obs)
            if shared:
                images = x[0, start:stop].to(th.dtype).reshape(stop - start, 1, s, s)
                h = F.conv2d(images, conv1_w, b1.reshape(-1), stride=CONV1[3])
            else:
                images = x[:, start:stop].transpose(0, 1).to(th.dtype)
                images = images.reshape(stop - start, num_pol, s, s)
                h = F.conv2d(images, conv1_w, b1.reshape(-1), stride=CONV1[3], groups=num_pol)
            h = F.conv2d(F.elu(h), conv2_w, b2.reshape(-1), stride=CONV2[3], groups=num_pol)
            # (B, P, n, n) -> (P, B, n * n)
            f = F.elu(h).reshape(stop - start, num_pol, n * n).transpose(0, 1)
            f = F.elu(torch.baddbmm(fb1.unsqueeze(1), f, fw1.transpose(1, 2)))
            f = torch.baddbmm(fb2.unsqueeze(1), f, fw2.transpose(1, 2))
            # depth_scores: (B, 1 or P, J) -> (P, B, J)
            out[:, start:stop] = f + self.depth_scores(images).transpose(0, 1)
        if single:
            out = out[0]
        return out.detach().numpy() if return_numpy else out


def check_depth_range(x: torch.Tensor) -> None:
    """Raises unless every entry of the depth images ``x`` lies in [0, 1] (NaN does not),
    naming the first that does not."""
    if not x.numel():
        return
    lo, hi = torch.aminmax(x)
    if not (lo >= 0 and hi <= 1):  # NaN fails both
        bad = ~((x >= 0) & (x <= 1))
        index = [int(i) for i in torch.nonzero(bad)[0]]
        raise ValueError(
            f"depth images must lie in [0, 1], got obs{index} = {float(x[tuple(index)])!r}"
        )


class VisionPolicyModule(torch.nn.Module):
    """One vision policy (module docstring): flattened depth images (B, obs_dim) in [0, 1] ->
    scores (B, J), the network's plus the fixed depth score."""

    def __init__(self, arch: VisionPolicyArchitecture):
        super().__init__()
        self.arch = arch
        self.conv1 = torch.nn.Conv2d(CONV1[1], CONV1[0], kernel_size=CONV1[2], stride=CONV1[3])
        self.conv2 = torch.nn.Conv2d(CONV2[1], CONV2[0], kernel_size=CONV2[2], stride=CONV2[3])
        self.fc1 = torch.nn.Linear(arch.feature_size**2, arch.hidden)
        self.fc2 = torch.nn.Linear(arch.hidden, arch.num_scores)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        arch = self.arch
        if obs.ndim != 2 or obs.shape[-1] != arch.obs_dim:
            raise ValueError(
                f"obs must have shape (B, {arch.obs_dim}) (flattened {arch.image_size} x "
                f"{arch.image_size} depth images), got {tuple(obs.shape)}"
            )
        check_depth_range(obs)
        images = obs.reshape(-1, 1, arch.image_size, arch.image_size)
        h = F.elu(self.conv2(F.elu(self.conv1(images))))
        h = self.fc2(F.elu(self.fc1(h.flatten(1))))
        return h + arch.depth_scores(images[:, 0])
