"""Networks of spec ``shared/spec/algorithm.md`` §3 (flax linen).

* ``NatureEncoder``: the MA2CL ``CNNLayer`` trunk (3 VALID convs) with a "pixel", "vae" or "ae"
  head; images stay uint8 until its first line.
* ``NatureDecoder``: its mirror with PyTorch ConvTranspose semantics (``transpose_kernel=True``).
* ``MLPBase`` (on-policy, layer_N = 2), ``Actor`` / ``Critic`` heads, the state-independent
  Gaussian std, and the pixel-MAPPO actor and critic.

The image networks take ``dtype``, the dtype their convolutions and large matmuls compute in
(``TrainConfig.precision``): None computes in float32 as the parameters are; ``jnp.bfloat16``
casts inputs and parameters to bfloat16 for those layers only. Parameters stay float32 (so the
optimiser state does), and every output (latents, the posterior, the reconstruction, the pixel
features after their LayerNorm) is float32, so the losses are computed in float32.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Callable, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.dtypes import promote_dtype
from jax import Array

RELU_GAIN = float(np.sqrt(2.0))
LOG_SIGMA_GAIN = 0.01
"""Gain of the log-sigma head (spec §3.8 [decision]): its pre-squash output starts near 0, so
log sigma starts near the midpoint of its range (-4 for [-10, 2]) and both KL terms start small
next to the reconstruction loss."""


def _orth(gain: float):
    return nn.initializers.orthogonal(scale=gain)


def _dense(features: int, gain: float = RELU_GAIN, name: str | None = None, dtype: Any = None) -> nn.Dense:
    return nn.Dense(features, kernel_init=_orth(gain), bias_init=nn.initializers.zeros, name=name, dtype=dtype)


STRIDED_CONV_FORMS = ("space_to_depth", "direct")
STRIDED_CONV: Literal["space_to_depth", "direct"] = "space_to_depth"
"""How the GPU program computes a VALID convolution whose stride divides its kernel (the trunk's
8x8/4 and 4x4/2): "direct" hands cuDNN the strided convolution; "space_to_depth" folds each
s x s block of the input into channels and runs a stride-1 convolution of ceil(k/s)^2 taps
(``_conv_space_to_depth``), the same function up to rounding. Read when a program is traced.
"space_to_depth" is the default since ``bench/learner_throughput.py --strided-conv
space_to_depth,direct`` on an H100 found it faster in fp32 and bf16 and quicker to compile
(docs/benchmarks.md); GPU runs before 6770cec used "direct". The CPU program uses neither
(``_conv_patches``)."""


def _conv_xla(x: Array, w: Array, stride: int, pad: int) -> Array:
    if STRIDED_CONV not in STRIDED_CONV_FORMS:
        raise ValueError(f"networks.STRIDED_CONV must be {' or '.join(map(repr, STRIDED_CONV_FORMS))}, "
                         f"got {STRIDED_CONV!r}")
    k = w.shape[0]
    if STRIDED_CONV == "space_to_depth" and stride > 1 and pad == 0 and k % stride == 0:
        return _conv_space_to_depth(x, w, stride)
    return jax.lax.conv_general_dilated(x, w, (stride, stride), [(pad, pad)] * 2,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _conv_space_to_depth(x: Array, w: Array, s: int) -> Array:
    """A VALID k x k convolution of stride s, k = m s, as a stride-1 m x m convolution of the input
    with each s x s block folded into its channels.

    y[i, j] = sum_{a, b < k} x[s i + a, s j + b] w[a, b] = sum_{p, q < m} X[i + p, j + q] W[p, q]
    with X[u, v, (r, t, c)] = x[s u + r, s v + t, c] and W[p, q, (r, t, c)] = w[s p + r, s q + t, c].
    The trunk's first layer has 4 input channels, a poor shape for the tensor cores (in bfloat16
    cuDNN ran it on a generic engine, the learner's slowest kernel: docs/benchmarks.md); folded,
    it is a 2 x 2 convolution of 64 channels. Rows past the last output's window are dropped."""
    k, c, f = w.shape[0], w.shape[2], w.shape[3]
    m = k // s
    ho, wo = (x.shape[1] - k) // s + 1, (x.shape[2] - k) // s + 1
    rows, cols = ho + m - 1, wo + m - 1  # the folded input's, each of s x s pixels
    x_folded = (x[:, :rows * s, :cols * s].reshape(-1, rows, s, cols, s, c).transpose(0, 1, 3, 2, 4, 5)
                .reshape(-1, rows, cols, s * s * c))
    w_folded = w.reshape(m, s, m, s, c, f).transpose(0, 2, 1, 3, 4, 5).reshape(m, m, s * s * c, f)
    return jax.lax.conv_general_dilated(x_folded, w_folded, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _conv_patches(x: Array, w: Array, stride: int, pad: int) -> Array:
    """The same convolution as k x k strided slices of the input and one matmul (im2col).

    XLA:CPU runs a convolution fast only in Eigen's layout, and rewrites the others (the weight
    and input gradients of a convolution are such) into it only in a program's entry computation,
    not inside a while loop's body; the training step runs inside ``lax.scan``, where those
    gradients took most of the learner's time (docs/benchmarks.md). Slices, pads and matmuls have
    no such limit."""
    k = w.shape[0]
    if pad:
        x = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    ho, wo = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    cols = [x[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride]
            for i in range(k) for j in range(k)]
    return jnp.concatenate(cols, axis=-1) @ w.reshape(-1, w.shape[-1])  # rows (i, j, c): HWIO's order


def conv2d(x: Array, w: Array, stride: int = 1, pad: int = 0) -> Array:
    """``lax.conv_general_dilated`` of NHWC images [B, H, W, C] and an HWIO kernel, symmetric zero
    padding ``pad``; on a CPU computed by ``_conv_patches`` (the platform picks the branch when
    the program is lowered, so a GPU program holds only the convolution)."""
    return jax.lax.platform_dependent(x, w, cpu=functools.partial(_conv_patches, stride=stride, pad=pad),
                                      default=functools.partial(_conv_xla, stride=stride, pad=pad))


class _ConvLayer(nn.Module):
    """The fields both convolution layers take: output ``features``, a square ``kernel`` and
    ``stride``, flax's initialisers, and ``dtype``, the compute dtype (None: as the input and the
    float32 kernel)."""

    features: int
    kernel: int
    stride: int
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros
    dtype: Any = None


class Conv(_ConvLayer):
    """``nn.Conv`` (VALID, square kernel and stride; same parameters ``kernel`` [k, k, in, f] and
    ``bias`` [f], same leading batch dimensions and ``dtype`` casts) computed by ``conv2d``."""

    @nn.compact
    def __call__(self, x: Array) -> Array:
        w = self.param("kernel", self.kernel_init, (self.kernel, self.kernel, x.shape[-1], self.features))
        b = self.param("bias", self.bias_init, (self.features,))
        x, w, b = promote_dtype(x, w, b, dtype=self.dtype)
        y = conv2d(x.reshape((-1,) + x.shape[-3:]), w, self.stride)
        return (y + b).reshape(x.shape[:-3] + y.shape[1:])


def _conv(features: int, kernel: int, stride: int, name: str, dtype: Any = None) -> Conv:
    return Conv(features, kernel, stride, kernel_init=_orth(RELU_GAIN), bias_init=nn.initializers.zeros, name=name,
                dtype=dtype)


class NatureTrunk(nn.Module):
    """Conv 8x8/4 (32), 4x4/2 (64), 3x3/1 (64), ReLU, VALID; [B, 48, 64, C] -> [B, 512]."""

    dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array) -> Array:
        x = obs.astype(self.dtype or jnp.float32) / 255.0 if obs.dtype == jnp.uint8 else obs
        x = nn.relu(_conv(32, 8, 4, "conv1", self.dtype)(x))
        x = nn.relu(_conv(64, 4, 2, "conv2", self.dtype)(x))
        x = nn.relu(_conv(64, 3, 1, "conv3", self.dtype)(x))
        return x.reshape(x.shape[:-3] + (-1,))


class PixelHead(nn.Module):
    """Dense 512 -> 64, ReLU, LayerNorm: the MA2CL CNNLayer output ``h``."""

    features: int = 64
    dtype: Any = None

    @nn.compact
    def __call__(self, x: Array) -> Array:
        h = nn.relu(_dense(self.features, name="fc", dtype=self.dtype)(x)).astype(jnp.float32)
        return nn.LayerNorm(epsilon=1e-5, name="ln")(h)


class NatureEncoder(nn.Module):
    """Shared image encoder. ``head``: 'vae' -> (mu, log_sigma), 'ae' -> z, 'pixel' -> h."""

    head: Literal["vae", "ae", "pixel"] = "vae"
    latent_dim: int = 64
    log_sigma_min: float = -10.0
    log_sigma_max: float = 2.0
    dtype: Any = None

    @nn.compact
    def __call__(self, obs: Array):
        h = PixelHead(dtype=self.dtype, name="pixel_head")(NatureTrunk(dtype=self.dtype, name="trunk")(obs))
        if self.head == "pixel":
            return h
        if self.head == "ae":
            z = _dense(self.latent_dim, 1.0, name="fc")(h)
            return jnp.tanh(nn.LayerNorm(epsilon=1e-5, name="ln")(z))
        mu = _dense(self.latent_dim, 1.0, name="mu")(h)
        s = _dense(self.latent_dim, LOG_SIGMA_GAIN, name="log_sigma")(h)
        lo, hi = self.log_sigma_min, self.log_sigma_max
        return mu, lo + 0.5 * (hi - lo) * (jnp.tanh(s) + 1.0)


class ConvTranspose(_ConvLayer):
    """PyTorch ``ConvTranspose2d`` (VALID): ``nn.ConvTranspose(transpose_kernel=True)`` computed by sub-pixels.

    Same parameters (kernel [k, k, features, in], bias) and outputs as the flax layer, but with a
    stride s > 1 it runs as one ordinary convolution of the input, with ceil(k/s)^2 taps and
    s^2 x features outputs, followed by a depth-to-space shuffle. XLA lowers the flax form to a
    convolution over the s-fold dilated input (zeros included); with 4 output channels that one
    kernel dominated the TRVAE learner step on an H100 (docs/benchmarks.md). With ``dtype`` set, the bias is still
    added in float32.
    """

    @nn.compact
    def __call__(self, x: Array) -> Array:
        k, s, f = self.kernel, self.stride, self.features
        c_in = x.shape[-1]
        w = self.param("kernel", self.kernel_init, (k, k, f, c_in))
        b = self.param("bias", self.bias_init, (f,))
        if self.dtype is not None:
            x, w = x.astype(self.dtype), w.astype(self.dtype)
        batch, (h, wd) = x.shape[:-3], x.shape[-3:-1]
        x = x.reshape((-1, h, wd, c_in))
        out_h, out_w = (h - 1) * s + k, (wd - 1) * s + k
        if s == 1:  # an ordinary convolution with the flipped kernel, fully padded
            kern = jnp.transpose(w[::-1, ::-1], (0, 1, 3, 2))  # [k, k, in, f]
            y = conv2d(x, kern, 1, k - 1)
        else:
            # y[s q + r] = sum_j x[q - j] w[r + s j]: pad the kernel to m = ceil(k / s) taps per phase,
            # K[d, ..., (r, c)] = w[r + s (m - 1 - d)], then one VALID conv of the input padded by m - 1.
            m = -(-k // s)
            wp = jnp.pad(w, ((0, m * s - k), (0, m * s - k), (0, 0), (0, 0)))  # [m s, m s, f, in]
            wp = wp.reshape(m, s, m, s, f, c_in)[::-1, :, ::-1]  # [d_y, r_y, d_x, r_x, f, in]
            kern = jnp.transpose(wp, (0, 2, 5, 1, 3, 4)).reshape(m, m, c_in, s * s * f)
            z = conv2d(x, kern, 1, m - 1)
            qh, qw = z.shape[1], z.shape[2]
            y = z.reshape(-1, qh, qw, s, s, f).transpose(0, 1, 3, 2, 4, 5).reshape(-1, qh * s, qw * s, f)
            y = y[:, :out_h, :out_w]
        return (y + b).reshape(batch + (out_h, out_w, f))


class NatureDecoder(nn.Module):
    """Mirror of the trunk: Dense d -> 512, ConvT 3x3/1 (64), 5x5/2 (32), 8x8/4 (C), linear out."""

    channels: int = 4
    dtype: Any = None

    @nn.compact
    def __call__(self, z: Array) -> Array:
        x = nn.relu(_dense(512, name="fc", dtype=self.dtype)(z)).reshape(z.shape[:-1] + (2, 4, 64))

        def deconv(f, k, s, gain, name):
            return ConvTranspose(f, k, s, kernel_init=_orth(gain), bias_init=nn.initializers.zeros, name=name,
                                 dtype=self.dtype)

        x = nn.relu(deconv(64, 3, 1, RELU_GAIN, "deconv1")(x))
        x = nn.relu(deconv(32, 5, 2, RELU_GAIN, "deconv2")(x))
        return deconv(self.channels, 8, 4, 1.0, "deconv3")(x).astype(jnp.float32)


class MLPBase(nn.Module):
    """on-policy MLPBase (layer_N = 2): LayerNorm(in), then 3 x (Dense 64, ReLU, LayerNorm).

    ``feature_norm=False`` drops the input LayerNorm (on-policy's ``use_feature_normalization``).
    That LayerNorm is scale-invariant: an input with few non-zero entries keeps only their ratios,
    so a drone flying straight up (KIN: only z and v_z non-zero) cannot read its height from it.
    """

    hidden: int = 64
    layers: int = 2
    feature_norm: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        if self.feature_norm:
            x = nn.LayerNorm(epsilon=1e-5, name="feature_norm")(x)
        for i in range(self.layers + 1):
            x = nn.LayerNorm(epsilon=1e-5, name=f"ln{i}")(nn.relu(_dense(self.hidden, name=f"fc{i}")(x)))
        return x


class GaussianStd(nn.Module):
    """State-independent std: 0.5 sigmoid(rho), rho0 = 1 (MA2CL), or exp(rho), rho0 = 0.

    ``std0`` > 0 starts the std there instead (rho0 = logit(2 std0) or log std0): the exploration
    noise ablation of ``ppo.action_std_init``; 0 keeps the parameterisation's own start.
    """

    action_dim: int
    kind: Literal["sigmoid", "exp"] = "sigmoid"
    std0: float = 0.0

    @nn.compact
    def __call__(self) -> Array:
        if self.std0 > 0:
            init = math.log(2 * self.std0 / (1 - 2 * self.std0)) if self.kind == "sigmoid" else math.log(self.std0)
        else:
            init = 1.0 if self.kind == "sigmoid" else 0.0
        rho = self.param("rho", nn.initializers.constant(init), (self.action_dim,))
        return 0.5 * jax.nn.sigmoid(rho) if self.kind == "sigmoid" else jnp.exp(rho)


class Actor(nn.Module):
    """Shared actor on a latent or a state vector: MLPBase -> mean (gain 0.01), and the std."""

    action_dim: int
    std_param: Literal["sigmoid", "exp"] = "sigmoid"
    std0: float = 0.0
    """Initial std (``GaussianStd``); 0 = the parameterisation's default."""
    feature_norm: bool = True
    """The input LayerNorm of its ``MLPBase``."""

    @nn.compact
    def __call__(self, x: Array) -> tuple[Array, Array]:
        mean = _dense(self.action_dim, 0.01, name="mean")(MLPBase(feature_norm=self.feature_norm, name="base")(x))
        return mean, GaussianStd(self.action_dim, self.std_param, self.std0, name="std")()


class Critic(nn.Module):
    """Centralised value on the concatenated agents' inputs [..., N * d] -> [...]."""

    feature_norm: bool = True
    """The input LayerNorm of its ``MLPBase``."""

    @nn.compact
    def __call__(self, x: Array) -> Array:
        return _dense(1, 1.0, name="value")(MLPBase(feature_norm=self.feature_norm, name="base")(x))[..., 0]


class PixelActor(nn.Module):
    """Pixel-MAPPO actor: trunk -> pixel head -> action mean (no MLP in between), and the std."""

    action_dim: int
    std_param: Literal["sigmoid", "exp"] = "sigmoid"
    dtype: Any = None
    std0: float = 0.0
    """Initial std (``GaussianStd``); 0 = the parameterisation's default."""

    @nn.compact
    def __call__(self, obs: Array) -> tuple[Array, Array]:
        h = NatureEncoder(head="pixel", dtype=self.dtype, name="encoder")(obs)
        mean = _dense(self.action_dim, 0.01, name="mean")(h)
        return mean, GaussianStd(self.action_dim, self.std_param, self.std0, name="std")()


class PixelCritic(nn.Module):
    """Pixel-MAPPO critic: its own trunk on all agents' frames stacked on channels [.., 48, 64, 4N]."""

    dtype: Any = None

    @nn.compact
    def __call__(self, stacked: Array) -> Array:
        return _dense(1, 1.0, name="value")(NatureEncoder(head="pixel", dtype=self.dtype, name="encoder")(stacked))[..., 0]


def param_count(params) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))
