"""A Nature-DQN-style convolutional torso (Mnih et al. 2015) over stacked frames, for learners
whose network input is a flat vector ``obs_env ++ one_hot(rm_state)`` whose first bytes are
frames (the host-environment tasks: ViZDoom, docs/host_envs.md).

Input layout (the last axis of ``x``, any leading axes):

- ``x[..., :H*W*C]``: the frames, ``uint8`` values (0..255) as floats, row-major ``[H, W, C]``
  with the stacked frames as channels (seed 001: 4 grey frames of 80 x 60);
- ``x[..., H*W*C:byte_inputs]``: further byte-valued inputs (game variables clipped to
  0..255, the "augmented network" of seed 001 section 3.3, without its pretrained model);
- ``x[..., byte_inputs:]``: the rest, unscaled (the RM state's one-hot).

The frames go through three ReLU conv layers (32 8x8 stride 4, 64 4x4 stride 2, 64 3x3
stride 1, VALID padding: Nature DQN), are flattened, get the other inputs concatenated
(bytes scaled by 1/255), and pass one ReLU dense layer of ``dense`` units (512); the output is
the torso's feature vector, on which a learner puts its heads. Initialisers: He-normal for the
conv kernels, :func:`rmjax.agents.networks.orthogonal` (``sqrt 2``) for the dense layer, zero
biases: no LAPACK (flax's orthogonal deadlocks XLA CPU under vmap).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from rmjax.agents.networks import orthogonal

NATURE_CONVS = ((32, 8, 4), (64, 4, 2), (64, 3, 1))  # (features, kernel, stride)


@dataclasses.dataclass(frozen=True)
class ConvConfig:
    """What a learner's config table gives to build the torso (``frame_shape`` is the task's;
    the Doom tasks' run defaults set it)."""

    frame_shape: tuple[int, int, int]  # H, W, C
    byte_inputs: int | None = None  # default: the frames only
    convs: tuple[tuple[int, int, int], ...] = NATURE_CONVS
    dense: int = 512

    def __post_init__(self):
        fs = tuple(self.frame_shape)
        if len(fs) != 3 or not all(isinstance(v, int) and v > 0 for v in fs):
            raise ValueError(f"frame_shape must be [height, width, channels], got "
                             f"{list(self.frame_shape)!r}")
        object.__setattr__(self, "frame_shape", fs)
        object.__setattr__(self, "convs", tuple(tuple(c) for c in self.convs))
        n = math.prod(fs)
        if self.byte_inputs is None:
            object.__setattr__(self, "byte_inputs", n)
        if not (isinstance(self.byte_inputs, int) and self.byte_inputs >= n):
            raise ValueError(f"byte_inputs must be an integer >= the frame size {n}, got "
                             f"{self.byte_inputs!r}")
        if not (isinstance(self.dense, int) and self.dense >= 1):
            raise ValueError(f"dense must be a positive integer, got {self.dense!r}")

    @classmethod
    def from_dict(cls, table: dict) -> "ConvConfig":
        return cls(**dict(table))


def parse_torso(value) -> "ConvConfig | None":
    """A learner's ``torso`` table (``kind = "nature"``, ``frame_shape``, ``byte_inputs``,
    ``convs``, ``dense``) as a :class:`ConvConfig`; ``None`` stays ``None``. ValueError names
    the bad field."""
    if value is None or isinstance(value, ConvConfig):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"torso must be a table (kind, frame_shape, ...), got {value!r}")
    table = dict(value)
    kind = table.pop("kind", "nature")
    if kind != "nature":
        raise ValueError(f"torso.kind must be 'nature', got {kind!r}")
    if "frame_shape" in table:
        table["frame_shape"] = tuple(table["frame_shape"])
    try:
        return ConvConfig.from_dict(table)
    except TypeError as exc:
        raise ValueError(f"torso: {exc}") from None


def conv_output_shape(frame_shape, convs=NATURE_CONVS) -> tuple[int, int, int]:
    """``[H', W', C']`` after the VALID conv stack (raises if the frames are too small)."""
    h, w, c = frame_shape
    for feats, k, s in convs:
        h, w, c = (h - k) // s + 1, (w - k) // s + 1, feats
        if h < 1 or w < 1:
            raise ValueError(f"frames of {list(frame_shape)} are too small for the conv stack")
    return h, w, c


class NatureTorso(nn.Module):
    """See the module doc. ``__call__(x [..., D]) -> [..., dense]``."""

    frame_shape: tuple[int, int, int]
    byte_inputs: int
    convs: tuple[tuple[int, int, int], ...] = NATURE_CONVS
    dense: int = 512

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = jnp.asarray(x, jnp.float32)
        lead, D = x.shape[:-1], x.shape[-1]
        H, W, C = self.frame_shape
        n = H * W * C
        if D < self.byte_inputs:
            raise ValueError(f"network input of {D} values is shorter than the "
                             f"{self.byte_inputs} byte inputs (frames {H}x{W}x{C})")
        x = x.reshape((-1, D))
        h = x[:, :n].reshape((-1, H, W, C)) * (1.0 / 255.0)
        for i, (feats, k, s) in enumerate(self.convs):
            h = nn.Conv(feats, (k, k), strides=(s, s), padding="VALID",
                        kernel_init=nn.initializers.he_normal(),
                        bias_init=nn.initializers.zeros, name=f"conv_{i}")(h)
            h = nn.relu(h)
        h = h.reshape((h.shape[0], -1))
        extras = jnp.concatenate([x[:, n:self.byte_inputs] * (1.0 / 255.0),
                                  x[:, self.byte_inputs:]], axis=-1)
        h = jnp.concatenate([h, extras], axis=-1)
        h = nn.Dense(self.dense, kernel_init=orthogonal(math.sqrt(2.0)),
                     bias_init=nn.initializers.zeros, name="dense")(h)
        h = nn.relu(h)
        return h.reshape(lead + (self.dense,))


def make_torso(cfg: ConvConfig) -> NatureTorso:
    return NatureTorso(cfg.frame_shape, int(cfg.byte_inputs), cfg.convs, cfg.dense)


class ConvQNetwork(nn.Module):
    """``Q(s, .)``: the torso and a linear layer of one output per action (Nature DQN);
    with ``dueling`` a value head too, ``V + A - mean A``."""

    torso: NatureTorso
    num_actions: int
    dueling: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = self.torso(x)
        adv = nn.Dense(self.num_actions, kernel_init=orthogonal(1.0),
                       bias_init=nn.initializers.zeros, name="action_value_out")(h)
        if not self.dueling:
            return adv
        value = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=nn.initializers.zeros,
                         name="state_value_out")(h)
        return value + adv - jnp.mean(adv, axis=-1, keepdims=True)
