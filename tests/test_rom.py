"""The CasADi rebuild of an L-LNN against the torch model and against finite differences."""
import dataclasses

import casadi as ca
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from export.reference import TorchReference  # noqa: E402
from export.verify import compare, latent_samples, physical_samples  # noqa: E402
from llnn_sym import ModelFolderError, load_rom, rom_from_arrays, rom_functions  # noqa: E402
from llnn_sym.architecture import ACTIVATION_NAMES, ModelConfig  # noqa: E402
from llnn_sym.nets import ACTIVATIONS, MLP  # noqa: E402
from training.model import ACTIVATIONS as TORCH_ACTIVATIONS  # noqa: E402
from training.model import LLNN, weight_arrays  # noqa: E402

TINY = dict(encoder_width=6, decoder_width=6, potential_depth=2, potential_width=8, kinetic_width=16)


def random_model(kinetic="structured", activation="gelu", n=3, m=2, seed=0, damping="hessian"):
    """A random LLNN with non-trivial normalization and damping, and its arrays."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = ModelConfig(n=n, m=m, kinetic=kinetic, activation=activation, damping=damping, **TINY)
    model = LLNN(cfg).double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))  # nonzero biases, off-init weights
    model.set_normalization(rng.normal(size=n), rng.uniform(0.5, 2.0, size=n), rng.uniform(0.5, 3))
    return cfg, model, weight_arrays(model)


def fd_jacobian(f, x, h=1e-6):
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((np.ravel(f(x + e)) - np.ravel(f(x - e))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("activation", ACTIVATION_NAMES)
def test_activations_match_torch_including_thresholds(activation):
    x = np.r_[np.linspace(-30, 30, 241), -1e-9, 0.0, 1e-9, 19.999, 20.001, 700.0, -700.0]
    ref = TORCH_ACTIVATIONS[activation]()(torch.as_tensor(x)).numpy()
    got = np.array(ca.Function("a", [s := ca.MX.sym("x", x.size)], [ACTIVATIONS[activation](s)])(x)).ravel()
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
@pytest.mark.parametrize("activation", ACTIVATION_NAMES)
def test_fused_gradient_and_hvp_equal_casadi_ad(activation, sym):
    """The hand-fused sweeps against CasADi's own AD of the same network, on points that cross
    every branch (elu's kink, softplus's threshold of 20)."""
    rng = np.random.default_rng(3)
    sizes = [3, 9, 9, 1]
    net = MLP(tuple(rng.normal(size=(b, a)) for a, b in zip(sizes[:-1], sizes[1:])),
              tuple(rng.normal(size=b) for b in sizes[1:]), activation)
    x, v = sym.sym("x", 3), sym.sym("v", 3)
    grad, hvp = net.gradient_and_hvp(x, v)
    alone, none = net.gradient_and_hvp(x)
    assert none is None
    ad = ca.gradient(net(x), x)
    np.testing.assert_allclose(np.array(ca.Function("g", [x], [alone - ad])(rng.normal(size=3))), 0, atol=1e-13)
    f = ca.Function("f", [x, v], [grad, hvp, ad, ca.jtimes(ad, x, v)])
    for scale in (0.3, 3.0, 30.0):
        got_g, got_h, want_g, want_h = (np.array(o) for o in f(scale * rng.normal(size=3), rng.normal(size=3)))
        np.testing.assert_allclose(got_g, want_g, rtol=1e-12, atol=1e-13 * np.abs(want_g).max())
        np.testing.assert_allclose(got_h, want_h, rtol=1e-12, atol=1e-13 * np.abs(want_h).max())
    X, V = sym.sym("X", 3, 4), sym.sym("V", 3, 4)  # four states as columns, the batched form
    Xv, Vv = rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
    per_state = np.hstack([np.vstack([np.array(o) for o in f(Xv[:, j], Vv[:, j])[:2]]) for j in range(4)])
    values = np.hstack([np.array(ca.Function("v", [x], [net(x)])(Xv[:, j])) for j in range(4)])
    for rows in (False, True):  # the products W (width, B) or (B, width) W^T
        batch = ca.Function("c", [X, V], [*net.gradient_and_hvp(X, V, rows), net.gradient_and_hvp(X, rows=rows)[0],
                                          net(X, rows)])
        grad, hvp, alone, value = (np.array(o) for o in batch(Xv, Vv))
        np.testing.assert_allclose(np.vstack([grad, hvp]), per_state, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(alone, grad, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(value, values, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("rows", [False, True])
@pytest.mark.parametrize("activation", ACTIVATION_NAMES)
def test_hessian_tangents_equal_casadi_ad(activation, rows):
    """MLP.hessian_tangents (Taylor mode by hand, third derivatives of the activation) against
    CasADi's AD of the network: gradient, K v, the Hessian's columns and d(K v)/dx, with and
    without v, on states across the activations' branches."""
    rng = np.random.default_rng(5)
    sizes = [3, 9, 9, 1]
    net = MLP(tuple(rng.normal(size=(b, a)) for a, b in zip(sizes[:-1], sizes[1:])),
              tuple(rng.normal(size=b) for b in sizes[1:]), activation)
    x, v = ca.MX.sym("x", 3), ca.MX.sym("v", 3)
    grad = ca.gradient(net(x), x)
    hvp = ca.mtimes(ca.jacobian(grad, x), v)
    ad = ca.Function("ad", [x, v], [grad, hvp, ca.jacobian(grad, x), ca.jacobian(hvp, x)])
    X, V = ca.MX.sym("X", 3, 4), ca.MX.sym("V", 3, 4)
    g, kv, ke, tv = net.hessian_tangents(X, V, rows)
    g_alone, none, ke_alone, none_too = net.hessian_tangents(X, rows=rows)
    assert none is None and none_too is None
    f = ca.Function("f", [X, V], [g, kv, ca.horzcat(*ke), ca.horzcat(*tv), g_alone, ca.horzcat(*ke_alone)])
    for scale in (0.3, 3.0, 30.0):
        Xv, Vv = scale * rng.normal(size=(3, 4)), rng.normal(size=(3, 4))
        got = [np.array(o) for o in f(Xv, Vv)]
        for j in range(4):  # state j: column j of the (3, 4) outputs, columns j, j + 4, j + 8 of the tangents
            want = [np.array(o) for o in ad(Xv[:, j], Vv[:, j])]
            pairs = [(got[0][:, j], want[0].ravel()), (got[1][:, j], want[1].ravel()), (got[2][:, j::4], want[2]),
                     (got[3][:, j::4], want[3]), (got[4][:, j], want[0].ravel()), (got[5][:, j::4], want[2])]
            for have, ref in pairs:
                np.testing.assert_allclose(have, ref, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(ref).max()))


@pytest.mark.parametrize("potential_degree,damping", [(0, "hessian"), (4, "hessian"), (4, "reference")])
def test_rom_ode_with_fused_potential_sweeps_equals_ad(potential_degree, damping):
    """The rebuilt ROM uses the fused sweeps; without them (CasADi's AD) the ode is the same."""
    cfg = ModelConfig(n=3, m=2, potential_degree=potential_degree, damping=damping, **TINY)
    arrays = weight_arrays(LLNN(cfg).double())
    rng = np.random.default_rng(0)
    for d in range(1, potential_degree + 1):
        arrays[f"potential.polynomial.{d}"] = rng.normal(size=(2,) * d)
    rom = rom_from_arrays(cfg, arrays)
    assert rom.potential_derivatives is not None
    fused, ad = rom.ode, dataclasses.replace(rom, potential_derivatives=None).ode
    x, u = rng.normal(size=(4, 16)), rng.normal(size=(3, 16))
    want = np.array(ad.map(16)(x, u))
    np.testing.assert_allclose(np.array(fused.map(16)(x, u)), want, rtol=1e-12, atol=1e-13 * np.abs(want).max())


@pytest.mark.parametrize("activation", ACTIVATION_NAMES)
@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_every_function_matches_torch(kinetic, activation):
    cfg, model, arrays = random_model(kinetic, activation)
    ref = TorchReference(model)
    batch = latent_samples(ref.evaluate, *physical_samples(arrays, 12, seed=1))
    flat = lambda name, args: ref.evaluate(name, *args).reshape(12, -1)  # noqa: E731
    report = compare(rom_functions(rom_from_arrays(cfg, arrays)), flat, batch, 1e-11, "test")
    assert set(report) == {"encode", "decode", "kinetic", "potential", "mass", "stiffness", "damping",
                           "latent_force", "force_q", "ode", "ode_implicit", "lift", "output"}


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_reference_damping_matches_torch_and_is_the_matrix_at_encode_0(kinetic):
    cfg, model, arrays = random_model(kinetic, damping="reference")
    ref = TorchReference(model)
    batch = latent_samples(ref.evaluate, *physical_samples(arrays, 12, seed=1))
    flat = lambda name, args: ref.evaluate(name, *args).reshape(12, -1)  # noqa: E731
    rom = rom_from_arrays(cfg, arrays)
    compare(rom_functions(rom), flat, batch, 1e-11, "test")  # raises on any difference
    hessian_rom = rom_from_arrays(ModelConfig(**{**cfg.to_dict(), "damping": "hessian"}), arrays)
    z0 = hessian_rom.encode_function(np.zeros(3))
    C0 = np.array(hessian_rom.damping_function(z0, np.zeros(2)))
    np.testing.assert_allclose(rom.params["damping_matrix"], C0, rtol=1e-14)
    for z, zdot in ((np.array([0.4, -1.0]), np.array([2.0, 0.3])), (np.array([-2.0, 1.5]), np.zeros(2))):
        np.testing.assert_allclose(np.array(rom.damping_function(z, zdot)), C0, rtol=1e-14)
    assert np.abs(C0 - np.array(hessian_rom.damping_function([0.4, -1.0], [2.0, 0.3]))).max() > 1e-3
    assert rom.params["damping"] == "reference" and hessian_rom.params["damping"] == "hessian"


def test_sx_rebuild_equals_mx_rebuild():
    cfg, _, arrays = random_model("mlp", "elu")
    mx, sx = (rom_functions(rom_from_arrays(cfg, arrays, sym)) for sym in ("MX", "SX"))
    x, u = np.array([0.2, -0.3, 0.5, 0.1]), np.array([0.4, -1.0, 0.3])
    np.testing.assert_allclose(np.array(sx["ode"](x, u)), np.array(mx["ode"](x, u)), rtol=1e-13)


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_derivatives_of_ode_and_potential_by_finite_differences(kinetic):
    cfg, _, arrays = random_model(kinetic, "softplus")
    F = rom_functions(rom_from_arrays(cfg, arrays))
    rng = np.random.default_rng(3)
    x, u, z = rng.normal(size=4) * 0.5, rng.normal(size=3), rng.normal(size=2) * 0.5
    xs, us, zs = ca.MX.sym("x", 4), ca.MX.sym("u", 3), ca.MX.sym("z", 2)
    xdot = F["ode"](xs, us)
    jac = ca.Function("ode_jacobian", [xs, us], [ca.jacobian(xdot, xs), ca.jacobian(xdot, us)])
    J_x, J_u = (np.array(a) for a in jac(x, u))
    np.testing.assert_allclose(J_x, fd_jacobian(lambda v: F["ode"](v, u), x), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(J_u, fd_jacobian(lambda v: F["ode"](x, v), u), rtol=1e-6, atol=1e-7)
    # Hessian of one ode component (second derivatives through the mass solve and the nets)
    w = rng.normal(size=4)
    hess = ca.Function("h", [xs, us], [ca.hessian(ca.dot(w, xdot), xs)[0]])
    grad = lambda v: np.array(jac(v, u)[0]).T @ w  # noqa: E731
    np.testing.assert_allclose(np.array(hess(x, u)), fd_jacobian(grad, x, 1e-5), rtol=1e-5, atol=1e-6)
    # stiffness = Hessian of the potential
    V = F["potential"]
    g = lambda v: fd_jacobian(lambda p: V(p), v, 1e-5).ravel()  # noqa: E731
    H = np.array(ca.Function("H", [zs], [ca.hessian(V(zs), zs)[0]])(z))
    np.testing.assert_allclose(H, fd_jacobian(g, z, 1e-4), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.array(F["stiffness"](z)), H, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("kinetic", ["structured", "mlp"])
def test_ode_is_consistent_with_latent_force_and_implicit_residual(kinetic):
    cfg, _, arrays = random_model(kinetic, "tanh")
    F = rom_functions(rom_from_arrays(cfg, arrays))
    rng = np.random.default_rng(4)
    x, u = rng.normal(size=4) * 0.5, rng.normal(size=3)
    xdot = np.array(F["ode"](x, u)).ravel()
    np.testing.assert_allclose(xdot[:2], x[2:])
    B = np.array(ca.Function("B", [z := ca.MX.sym("z", 2)], [ca.jacobian(F["decode"](z), z)])(x[:2])).T
    f_z = np.array(F["latent_force"](x[:2], x[2:], xdot[2:])).ravel()
    np.testing.assert_allclose(f_z, B @ u, rtol=1e-10, atol=1e-12)  # M zddot + bias = J_dec^T u
    np.testing.assert_allclose(np.array(F["ode_implicit"](xdot, x, u)).ravel(), 0, atol=1e-11)


def test_structured_mass_is_positive_definite_even_for_large_weights():
    cfg, _, arrays = random_model("structured", "gelu", n=4, m=3)
    arrays = {k: v * (5 if k.startswith("kinetic") else 1) for k, v in arrays.items()}
    F = rom_functions(rom_from_arrays(cfg, arrays))
    for z in np.random.default_rng(5).normal(size=(50, 3)) * 3:
        M = np.array(F["mass"](z, np.zeros(3)))
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0
    # closed form mass = Hessian of the kinetic energy
    z, zd = ca.MX.sym("z", 3), ca.MX.sym("zd", 3)
    H = ca.Function("H", [z, zd], [ca.hessian(F["kinetic"](z, zd), zd)[0]])
    p = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(np.array(H(p, p)), np.array(F["mass"](p, p)), rtol=1e-12)


def test_metadata_and_names():
    cfg, model, arrays = random_model("mlp", "elu")
    s = rom_from_arrays(cfg, arrays, name="r")
    assert (s.n, s.m, s.params["kinetic"]) == (3, 2, "mlp")
    assert s.params["alpha"] == pytest.approx(float(model.alpha.detach())) and s.params["beta"] > 0
    F = rom_functions(s)
    assert F["mass"].name_in() == ["z", "zdot"] and F["force_q"].name_out() == ["f_q"]
    assert F["ode"].name_in() == ["x", "u"] and F["ode_implicit"].name_in() == ["xdot", "x", "u"]


def test_missing_or_misshapen_arrays_are_named():
    cfg, _, arrays = random_model()
    broken = {k: v for k, v in arrays.items() if k != "potential.layers.1.bias"}
    with pytest.raises(ModelFolderError, match=r"potential\.layers\.1\.bias is missing"):
        rom_from_arrays(cfg, broken)
    arrays["encoder.layers.0.weight"] = arrays["encoder.layers.0.weight"][:, :2]
    with pytest.raises(ModelFolderError, match=r"encoder\.layers\.0\.weight has shape"):
        rom_from_arrays(cfg, arrays)


def test_run_folder_round_trip(tmp_path):
    from safetensors.numpy import save_file

    cfg, _, arrays = random_model("structured", "gelu")
    save_file(arrays, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.toml").write_text(
        "[model]\nn = 3\nm = 2\n" + "".join(f"{k} = {v}\n" for k, v in TINY.items())
    )
    s = load_rom(tmp_path)
    x, u = np.array([0.1, 0.2, -0.3, 0.4]), np.array([1.0, 0.0, -1.0])
    np.testing.assert_array_equal(np.array(s.ode(x, u)), np.array(rom_from_arrays(cfg, arrays).ode(x, u)))
    (tmp_path / "config.toml").write_text("[model]\nn = 3\nm = 2\n")  # widths no longer match
    with pytest.raises(ModelFolderError, match="has shape"):
        load_rom(tmp_path)


@pytest.mark.parametrize("damping, manifold", [("quadratic", "quadratic"), ("constant", "linear")])
def test_learned_damping_and_manifold_match_torch(damping, manifold):
    """model.damping = "quadratic" or "constant" (a learned P), model.manifold: every contract
    function to 1e-11 of torch."""
    torch.manual_seed(2)
    cfg = ModelConfig(n=4, m=2, damping=damping, manifold=manifold, decoder_depth=0, **TINY)
    model = LLNN(cfg).double()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
        if manifold == "quadratic":
            model.manifold.copy_(0.5 * torch.randn_like(model.manifold))
        model.damping_scale.fill_(0.8)
    model.set_normalization(np.linspace(-0.2, 0.3, 4), np.linspace(0.5, 2.0, 4), 1.5)
    arrays = weight_arrays(model)
    ref = TorchReference(model)
    batch = latent_samples(ref.evaluate, *physical_samples(arrays, 12, seed=1))
    flat = lambda name, args: ref.evaluate(name, *args).reshape(12, -1)  # noqa: E731
    rom = rom_from_arrays(cfg, arrays)
    compare(rom_functions(rom), flat, batch, 1e-11, "test")
    C = np.array(rom.damping_function([0.4, -0.7], [0.0, 0.0]))
    C0 = np.array(rom.damping_function([0.0, 0.0], [0.0, 0.0]))
    rayleigh = np.array(rom_from_arrays(dataclasses.replace(cfg, damping="reference"), arrays)
                        .damping_function([0.0, 0.0], [0.0, 0.0]))
    assert np.linalg.eigvalsh(C - rayleigh).min() > -1e-12  # the learned part dissipates
    assert np.abs(C0 - rayleigh).max() > 1e-3  # and is there
    if damping == "quadratic":  # grows with z
        assert np.abs(C - C0).max() > 1e-3
    else:
        np.testing.assert_allclose(C, C0, rtol=1e-14, atol=1e-14)
