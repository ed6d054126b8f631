"""Layer shapes and parameter counts of spec §3, and the init choices that matter."""

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import networks as nets

KEY = jax.random.PRNGKey(0)
IMG = jnp.zeros((2, 48, 64, 4), jnp.uint8)


def test_encoder_shapes_and_parameter_count():
    enc = nets.NatureEncoder(head="vae", latent_dim=64)
    params = enc.init(KEY, IMG)
    assert nets.param_count(params) == 119_264
    _, inter = enc.apply(params, IMG, capture_intermediates=True, mutable=["intermediates"])
    t = inter["intermediates"]["trunk"]
    assert t["conv1"]["__call__"][0].shape == (2, 11, 15, 32)
    assert t["conv2"]["__call__"][0].shape == (2, 4, 6, 64)
    assert t["conv3"]["__call__"][0].shape == (2, 2, 4, 64)
    sizes = {k: nets.param_count(v) for k, v in params["params"]["trunk"].items()}
    assert sizes == {"conv1": 8_224, "conv2": 32_832, "conv3": 36_928}
    assert nets.param_count(params["params"]["pixel_head"]["fc"]) == 32_832


def test_decoder_shapes_and_parameter_count():
    dec = nets.NatureDecoder()
    z = jnp.zeros((3, 64))
    params = dec.init(KEY, z)
    assert nets.param_count(params) == 129_636
    out, inter = dec.apply(params, z, capture_intermediates=True, mutable=["intermediates"])
    i = inter["intermediates"]
    assert i["deconv1"]["__call__"][0].shape == (3, 4, 6, 64)
    assert i["deconv2"]["__call__"][0].shape == (3, 11, 15, 32)
    assert out.shape == (3, 48, 64, 4)
    sizes = {k: nets.param_count(v) for k, v in params["params"].items()}
    assert sizes == {"fc": 33_280, "deconv1": 36_928, "deconv2": 51_232, "deconv3": 8_196}


def test_log_sigma_squash_bounds_and_init():
    enc = nets.NatureEncoder(head="vae")
    params = enc.init(KEY, IMG)
    rng = np.random.default_rng(0)
    img = jnp.asarray(rng.integers(0, 256, size=(8, 48, 64, 4)), jnp.uint8)
    mu, ls = enc.apply(params, img)
    assert mu.shape == ls.shape == (8, 64)
    assert float(ls.min()) >= -10.0 and float(ls.max()) <= 2.0
    # big pre-activations saturate at the bounds exactly as the formula says
    f = lambda s: -10.0 + 0.5 * 12.0 * (jnp.tanh(s) + 1.0)  # noqa: E731
    np.testing.assert_allclose(f(jnp.asarray([-50.0, 0.0, 50.0])), [-10.0, -4.0, 2.0])
    # spec §3.1/§3.8: the head starts at s ~ 0, i.e. log sigma ~ f(0) = -4 on every dim (with
    # gain 1, s ~ N(0, 1) and dims spread over [-10, 2]: 27 % below -8 at the paper's init)
    assert float(jnp.abs(ls - f(0.0)).max()) < 0.5
    # uint8 images are scaled by 1/255 inside the encoder
    np.testing.assert_allclose(enc.apply(params, img)[0], enc.apply(params, img.astype(jnp.float32) / 255.0)[0], atol=1e-5)


@pytest.mark.parametrize("kind, std0", [("sigmoid", 0.1), ("sigmoid", 0.45), ("exp", 0.1), ("exp", 2.0)])
def test_gaussian_std_starts_at_the_asked_std(kind, std0):
    p = nets.GaussianStd(3, kind, std0).init(KEY)
    rho = np.asarray(p["params"]["rho"], np.float64)
    # the parameterisations' closed forms, evaluated on the stored rho
    std = 0.5 / (1 + np.exp(-rho)) if kind == "sigmoid" else np.exp(rho)
    np.testing.assert_allclose(std, std0, rtol=1e-6)
    # 0 keeps the defaults: rho0 = 1 (std 0.366) and rho0 = 0 (std 1)
    np.testing.assert_array_equal(nets.GaussianStd(3, kind).init(KEY)["params"]["rho"], 1.0 if kind == "sigmoid" else 0.0)


@pytest.mark.parametrize("std_param, std0, want", [("sigmoid", 0.2, 0.2), ("exp", 0.0, 1.0), ("exp", 2.0, 2.0)])
def test_std_options_reach_every_variants_policy(std_param, std0, want):
    """ppo.std_param and ppo.action_std_init build each variant's std parameter: rho read back
    through the parameterisation's own closed form gives the asked std (exp's default start is 1)."""
    from trvae_jax import config, variants

    closed_form = {"sigmoid": lambda r: 0.5 / (1 + np.exp(-r)), "exp": np.exp}[std_param]
    for name in ("truestate", "pixels", "trvae", "ma2cl", "mat"):
        cfg = config.make_config("cpu-smoke", variant=name, ppo={"std_param": std_param, "action_std_init": std0})
        config.validate(cfg)
        params = variants.get(name).make(cfg, 3).init(KEY, 2)
        rhos = [np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(params)
                if "std" in jax.tree_util.keystr(k) and "rho" in jax.tree_util.keystr(k)]
        assert len(rhos) == 1, name
        np.testing.assert_allclose(closed_form(rhos[0].astype(np.float64)), want, rtol=1e-6, err_msg=name)


def test_actor_critic_heads():
    actor = nets.Actor(action_dim=3)
    p = actor.init(KEY, jnp.zeros((5, 64)))
    mean, std = actor.apply(p, jnp.ones((5, 64)))
    assert mean.shape == (5, 3) and std.shape == (3,)
    np.testing.assert_allclose(std, 0.5 / (1 + np.exp(-1.0)), rtol=1e-6)  # 0.366 at init
    assert float(jnp.abs(mean).max()) < 0.1  # gain 0.01 output layer
    assert set(p["params"]["base"]) == {"feature_norm", "fc0", "ln0", "fc1", "ln1", "fc2", "ln2"}
    critic = nets.Critic()
    pc = critic.init(KEY, jnp.zeros((5, 256)))
    assert critic.apply(pc, jnp.ones((5, 256))).shape == (5,)
    assert pc["params"]["base"]["fc0"]["kernel"].shape == (256, 64)
    # orthogonal init: W^T W = gain^2 I for the square hidden layers
    w = np.asarray(pc["params"]["base"]["fc1"]["kernel"])
    np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(64), atol=1e-4)


def test_input_layernorm_keeps_only_the_ratios_of_a_sparse_state():
    """The MLPBase's input LayerNorm is scale-invariant (LN(c x) = LN(x) up to its epsilon): a
    climbing leader's KIN vector (only z / 5 and v_z non-zero) at twice the height and speed gives
    the same features, so the height cannot be read; ``feature_norm=False`` keeps the scale once the
    first layer has a bias (at init every bias is 0 and ReLU-LayerNorm layers are scale-invariant too)."""
    x = np.zeros((1, 12), np.float32)
    x[0, 2], x[0, 8] = 0.1, 0.4  # z = 0.5 m, v_z = 0.4 m/s
    for norm in (True, False):
        base = nets.MLPBase(feature_norm=norm)
        p = base.init(KEY, jnp.asarray(x))
        assert ("feature_norm" in p["params"]) == norm
        bias = np.random.default_rng(0).normal(0.0, 0.1, 64).astype(np.float32)  # as a trained net has
        p = {"params": {**p["params"], "fc0": {**p["params"]["fc0"], "bias": jnp.asarray(bias)}}}
        gap = float(jnp.max(jnp.abs(base.apply(p, jnp.asarray(2 * x)) - base.apply(p, jnp.asarray(x)))))
        assert (gap < 1e-2) if norm else (gap > 0.1), (norm, gap)


def test_pixel_mappo_nets():
    pa = nets.PixelActor(action_dim=4)
    p = pa.init(KEY, IMG)
    m, s = pa.apply(p, IMG)
    assert m.shape == (2, 4) and s.shape == (4,)
    pc = nets.PixelCritic()
    stacked = jnp.zeros((2, 48, 64, 16), jnp.uint8)
    q = pc.init(KEY, stacked)
    assert pc.apply(q, stacked).shape == (2,)
    assert q["params"]["encoder"]["trunk"]["conv1"]["kernel"].shape == (8, 8, 16, 32)


@pytest.mark.parametrize("k,s,c_in,f,hw", [(8, 4, 32, 4, (11, 15)), (5, 2, 64, 32, (4, 6)), (3, 1, 64, 64, (2, 4)),
                                            (3, 2, 3, 5, (3, 2)), (4, 4, 2, 3, (2, 3))])
def test_subpixel_conv_transpose_equals_flax_conv_transpose(k, s, c_in, f, hw):
    """Our sub-pixel ConvTranspose against flax's (PyTorch semantics): same params, same outputs."""
    x = jax.random.normal(jax.random.PRNGKey(0), (3,) + hw + (c_in,))
    ours = nets.ConvTranspose(f, k, s, bias_init=nn.initializers.normal(1.0))
    params = ours.init(jax.random.PRNGKey(1), x)
    ref = nn.ConvTranspose(f, (k, k), (s, s), padding="VALID", transpose_kernel=True)
    assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, ref.init(jax.random.PRNGKey(1), x))
    with jax.default_matmul_precision("highest"):
        got, want = ours.apply(params, x), ref.apply(params, x)
    assert got.shape == want.shape == (3, (hw[0] - 1) * s + k, (hw[1] - 1) * s + k, f)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    # and against the definition y[s i + t] += x[i] w[t] (PyTorch ConvTranspose2d), in numpy
    w, b, xn = np.asarray(params["params"]["kernel"]), np.asarray(params["params"]["bias"]), np.asarray(x)
    y = np.zeros(want.shape) + b
    for i in range(hw[0]):
        for j in range(hw[1]):
            y[:, s * i:s * i + k, s * j:s * j + k] += np.einsum("nc,hwfc->nhwf", xn[:, i, j], w)
    np.testing.assert_allclose(np.asarray(got), y, rtol=1e-5, atol=1e-5)


def _operand_dtypes(fn, *args):
    """(primitive, operand dtypes) of every convolution and matmul in ``fn``'s jaxpr (nested jaxprs included)."""
    seen = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name in ("conv_general_dilated", "dot_general"):
                seen.append((eqn.primitive.name, tuple(str(v.aval.dtype) for v in eqn.invars)))
            for p in eqn.params.values():  # pjit / custom_jvp bodies, the branches of conv2d's platform cond
                for sub in p if isinstance(p, tuple) else (p,):
                    if hasattr(sub, "jaxpr"):
                        walk(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return seen


def test_bf16_image_networks_compute_in_bf16_with_float32_params_and_outputs():
    """precision='bf16': the convs (both of ``conv2d``'s forms: the convolution, and on a CPU the
    matmul of the patches) and the trunk's matmuls take bfloat16 operands, the parameters and
    every output stay float32, and the outputs agree with the float32 networks on the same
    parameters to bfloat16's resolution (8 bits of mantissa, a few layers deep)."""
    img = jax.random.randint(KEY, (8, 48, 64, 4), 0, 256).astype(jnp.uint8)
    z = jax.random.normal(KEY, (8, 64))
    enc32, enc16 = nets.NatureEncoder("vae"), nets.NatureEncoder("vae", dtype=jnp.bfloat16)
    dec32, dec16 = nets.NatureDecoder(), nets.NatureDecoder(dtype=jnp.bfloat16)
    jit = jax.jit  # op by op, each of these pays per-op compiles
    pe, pd = jit(enc16.init)(KEY, img), jit(dec16.init)(KEY, z)
    assert {str(x.dtype) for x in jax.tree.leaves((pe, pd))} == {"float32"}
    (mu32, ls32), (mu16, ls16) = jit(enc32.apply)(pe, img), jit(enc16.apply)(pe, img)
    r32, r16 = jit(dec32.apply)(pd, z), jit(dec16.apply)(pd, z)
    for x in (mu16, ls16, r16):
        assert x.dtype == jnp.float32
    np.testing.assert_allclose(mu16, mu32, atol=0.05 * float(jnp.abs(mu32).max()))
    np.testing.assert_allclose(ls16, ls32, atol=0.05)
    np.testing.assert_allclose(r16, r32, atol=0.05 * float(jnp.abs(r32).max()))
    assert float(jnp.abs(mu16 - mu32).max()) > 0  # the bf16 path is not the fp32 one
    ops16 = _operand_dtypes(lambda p: enc16.apply(p, img), pe)
    ops32 = _operand_dtypes(lambda p: enc32.apply(p, img), pe)
    convs16 = [d for name, d in ops16 if name == "conv_general_dilated"]
    assert len(convs16) == 3 and all(d == ("bfloat16", "bfloat16") for d in convs16)
    # the 3 patch matmuls and the pixel head's 512 -> 64 in bf16; the mu and log-sigma heads in float32
    assert sorted(d for name, d in ops16 if name == "dot_general") == [("bfloat16", "bfloat16")] * 4 + [("float32", "float32")] * 2
    assert all(d == ("float32", "float32") for _, d in ops32) and len(ops32) == 9
    dec_ops = _operand_dtypes(lambda p: dec16.apply(p, z), pd)
    deconvs = [d for name, d in dec_ops if name == "conv_general_dilated"]
    assert len(deconvs) == 3 and all(d == ("bfloat16", "bfloat16") for d in deconvs)
    assert [d for name, d in dec_ops if name == "dot_general"] == [("bfloat16", "bfloat16")] * 4  # fc, 3 patch matmuls
    grads = jit(jax.grad(lambda p: enc16.apply(p, img)[0].sum()))(pe)
    assert {str(x.dtype) for x in jax.tree.leaves(grads)} == {"float32"}


def test_bf16_pixel_nets_keep_float32_outputs():
    img = jax.random.randint(KEY, (2, 48, 64, 4), 0, 256).astype(jnp.uint8)
    actor32, actor16 = nets.PixelActor(4), nets.PixelActor(4, dtype=jnp.bfloat16)
    p = actor16.init(KEY, img)
    (m16, s16), (m32, s32) = actor16.apply(p, img), actor32.apply(p, img)
    assert m16.dtype == jnp.float32 and s16.dtype == jnp.float32
    np.testing.assert_allclose(m16, m32, atol=2e-3)
    np.testing.assert_array_equal(s16, s32)  # the std is a parameter, not a network output


@pytest.mark.parametrize("k,s,pad,c_in,f,hw", [(8, 4, 0, 4, 32, (48, 64)), (4, 2, 0, 32, 64, (11, 15)),
                                                (3, 1, 2, 64, 64, (2, 4)), (3, 1, 1, 7, 20, (5, 6)), (5, 3, 0, 3, 5, (13, 11))])
def test_conv_patches_equal_xla_convolution_with_gradients(k, s, pad, c_in, f, hw):
    """conv2d's CPU form (strided slices and one matmul) against XLA's convolution: the outputs
    and both gradients (the weight gradient is the convolution XLA:CPU runs slowly in a loop)."""
    x = jax.random.normal(jax.random.PRNGKey(0), (3,) + hw + (c_in,))
    w = jax.random.normal(jax.random.PRNGKey(1), (k, k, c_in, f)) / k
    r = jax.random.normal(jax.random.PRNGKey(2), nets._conv_xla(x, w, s, pad).shape)
    with jax.default_matmul_precision("highest"):
        outs = [(conv(x, w, s, pad), jax.grad(lambda x, w: (conv(x, w, s, pad) * r).sum(), (0, 1))(x, w))
                for conv in (nets._conv_patches, nets._conv_xla)]
    for got, want in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4 * float(jnp.abs(want).max()))


@pytest.mark.parametrize("k,s,c_in,f,hw", [(8, 4, 4, 32, (48, 64)), (4, 2, 32, 64, (11, 15)), (6, 3, 2, 5, (13, 11)),
                                            (4, 4, 3, 2, (9, 10)), (2, 2, 5, 3, (4, 4))])
def test_space_to_depth_conv_equals_the_strided_convolution_with_gradients(k, s, c_in, f, hw):
    """The GPU form of a strided VALID conv (each s x s block folded into channels, a stride-1
    conv of ceil(k/s)^2 taps) against XLA's strided convolution: outputs and both gradients, for
    the trunk's two strided layers and shapes whose last rows and columns no window reaches."""
    x = jax.random.normal(jax.random.PRNGKey(0), (3,) + hw + (c_in,))
    w = jax.random.normal(jax.random.PRNGKey(1), (k, k, c_in, f)) / k

    def strided(x, w, s):
        return jax.lax.conv_general_dilated(x, w, (s, s), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    r = jax.random.normal(jax.random.PRNGKey(2), strided(x, w, s).shape)
    assert r.shape[1:3] == ((hw[0] - k) // s + 1, (hw[1] - k) // s + 1)
    with jax.default_matmul_precision("highest"):
        outs = [(conv(x, w, s), jax.grad(lambda x, w: (conv(x, w, s) * r).sum(), (0, 1))(x, w))
                for conv in (nets._conv_space_to_depth, strided)]
    for got, want in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-4 * float(jnp.abs(want).max()))


@pytest.mark.parametrize("form,strides", [("space_to_depth", {"[1, 1]"}), ("direct", {"[1, 1]", "[2, 2]", "[4, 4]"})])
def test_strided_conv_form_decides_the_gpu_programs_strides(monkeypatch, form, strides):
    """networks.STRIDED_CONV: folded, the encoder's GPU program (forward and gradient) holds only
    stride-1 convolutions; direct, the trunk's 8x8/4 and 4x4/2 reach cuDNN as strided ones."""
    monkeypatch.setattr(nets, "STRIDED_CONV", form)
    jax.clear_caches()  # the form is read when a program is traced
    enc, img = nets.NatureEncoder("vae"), jnp.zeros((2, 48, 64, 4), jnp.uint8)
    pe = enc.init(KEY, img)
    text = jax.jit(jax.grad(lambda p: enc.apply(p, img)[0].sum())).trace(pe).lower(lowering_platforms=("cuda",)).as_text()
    assert set(re.findall(r"stablehlo\.convolution.*?stride = (\[[0-9, ]+\])", text)) == strides
    jax.clear_caches()
    monkeypatch.setattr(nets, "STRIDED_CONV", "folded")
    with pytest.raises(ValueError, match="STRIDED_CONV must be 'space_to_depth' or 'direct', got 'folded'"):
        nets._conv_xla(jnp.zeros((1, 8, 8, 1)), jnp.zeros((4, 4, 1, 1)), 4, 0)


def test_image_networks_lower_to_convolutions_on_gpu_and_to_none_on_cpu():
    """The platform picks conv2d's form: a GPU program of the encoder's and decoder's gradients
    holds XLA convolutions (cuDNN's), and the compiled CPU program none (all patch matmuls)."""
    enc, dec = nets.NatureEncoder("vae"), nets.NatureDecoder()
    img, z = jnp.zeros((2, 48, 64, 4), jnp.uint8), jnp.zeros((2, 64))
    pe, pd = enc.init(KEY, img), dec.init(KEY, z)

    def grads(pe, pd):
        return jax.grad(lambda pe, pd: enc.apply(pe, img)[0].sum() + dec.apply(pd, z).sum(), (0, 1))(pe, pd)

    traced = jax.jit(grads).trace(pe, pd)
    assert "stablehlo.convolution" in traced.lower(lowering_platforms=("cuda",)).as_text()
    cpu = traced.lower(lowering_platforms=("cpu",))
    assert "stablehlo.convolution" not in cpu.as_text() and " convolution(" not in cpu.compile().as_text()
