"""Equilibria, linearization, modal analysis and the nlsys adapter, checked independently."""
import casadi as ca
import control
import numpy as np
import pytest
from scipy.optimize import root

from llnn_sym import ConstantDamping, MechanicalSystem, duffing_chain, five_dof, two_dof
from llnn_sym.equilibria import default_region, equilibria
from llnn_sym.linearize import linearize, modes, nlsys
from llnn_sym.systems import chain_matrix

RNG = np.random.default_rng(1)


def two_dof_potential(q, L0=1.0):
    """Eq. (A.3)-(A.5) in numpy, independent of the CasADi model."""
    Lx, Ly = np.hypot(L0 + q[0], q[1]), np.hypot(q[0], L0 + q[1])
    return 0.5 * (Lx - L0) ** 2 + 0.5 * (Ly - L0) ** 2


def fd_gradient(f, q, h=1e-6):
    return np.array([(f(q + h * e) - f(q - h * e)) / (2 * h) for e in np.eye(q.size)])


def fd_jacobian(f, x, h=1e-6):
    return np.stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(x.size)], axis=1)


# --------------------------------------------------------------------------- equilibria
def test_two_dof_equilibria_positions_classes_and_energies():
    found = equilibria(two_dof())
    assert [e.stability for e in found] == ["stable", "stable", "saddle", "saddle", "saddle"]
    stable = sorted(tuple(np.round(e.z, 9)) for e in found[:2])
    assert stable == [(-1.0, -1.0), (0.0, 0.0)]
    for e in found[:2]:
        assert abs(e.V) < 1e-12
        np.testing.assert_allclose(e.q, e.z)
        assert np.all(e.eigenvalues.real < 0)
    # saddles by an independent computation: root of a finite-difference gradient of a numpy V
    grad = lambda q: fd_gradient(two_dof_potential, q)  # noqa: E731
    for e in found[2:]:
        ref = root(grad, e.z + 0.05, tol=1e-12)
        assert ref.success
        np.testing.assert_allclose(e.z, ref.x, atol=1e-7)
        np.testing.assert_allclose(e.V, two_dof_potential(ref.x), atol=1e-10)
        hess = fd_jacobian(grad, ref.x, 1e-4)
        np.testing.assert_allclose(e.stiffness_eigenvalues, np.linalg.eigvalsh(hess), atol=1e-5)
        assert np.sum(np.linalg.eigvalsh(hess) < 0) == 1
    np.testing.assert_allclose(found[2].z, [-0.5, -0.5], atol=1e-12)
    np.testing.assert_allclose(found[2].V, (np.sqrt(0.5) - 1) ** 2, atol=1e-12)


def test_static_deflection_of_five_dof_under_a_tip_force():
    u = np.array([0, 0, 0, 0, 0.4])
    (e,) = equilibria(five_dof(), u=u)
    assert e.stability == "stable"
    q = e.z
    np.testing.assert_allclose(chain_matrix(5, 1.0) @ q + 0.5 * q**3, u, atol=1e-12)
    assert np.all(q > 0) and np.all(np.diff(q) > 0)


def test_region_and_starts_are_honoured():
    found = equilibria(two_dof(), region=([-0.3, -0.3], [0.3, 0.3]), starts=[[0.2, 0.1]])
    assert len(found) == 1 and np.allclose(found[0].z, 0, atol=1e-12)
    lo, hi = default_region(two_dof())
    np.testing.assert_array_equal(lo, [-2, -2])
    np.testing.assert_array_equal(hi, [1, 1])


# --------------------------------------------------------------------------- linearization
def test_linearize_two_dof_matches_finite_differences_and_names():
    s = two_dof()
    x0, u0 = RNG.uniform(-0.7, 0.7, 4), RNG.normal(size=2)
    ss, point = linearize(s, x0, u0)
    f = lambda x, u: np.array(s.ode(x, u), float).ravel()  # noqa: E731
    np.testing.assert_allclose(ss.A, fd_jacobian(lambda x: f(x, u0), x0), atol=1e-7)
    np.testing.assert_allclose(ss.B, fd_jacobian(lambda u: f(x0, u), u0), atol=1e-7)
    np.testing.assert_allclose(ss.C, np.eye(4))
    assert ss.input_labels == ["F_q1", "F_q2"]
    assert ss.state_labels == ["q1", "q2", "q1_dot", "q2_dot"]
    np.testing.assert_array_equal(point.x, x0)
    np.testing.assert_array_equal(point.y, x0)


def test_linearize_five_dof_at_rest_is_the_analytic_M_C_K():
    ss, _ = linearize(five_dof(), np.zeros(10), input_matrix=np.eye(5)[:, [4]])
    K, C, Minv = chain_matrix(5, 1.0), chain_matrix(5, 0.9), np.eye(5)
    A = np.block([[np.zeros((5, 5)), np.eye(5)], [-Minv @ K, -Minv @ C]])
    np.testing.assert_allclose(ss.A, A, atol=1e-14)
    np.testing.assert_allclose(ss.B, np.r_[np.zeros(5), Minv[:, 4]][:, None], atol=1e-14)
    assert ss.input_labels == ["F_q5"]


def test_nlsys_adapter_linearizes_like_python_control_finite_differences():
    sysio = nlsys(two_dof(), input_matrix=[[1.0], [0.5]])
    x0, v0 = np.array([0.2, -0.3, 0.1, 0.4]), np.array([0.7])
    exact = sysio.linearize(x0, v0, copy_names=True)
    fd = control.NonlinearIOSystem.linearize(sysio, x0, v0, eps=1e-7, copy_names=True)
    for M in "ABCD":
        np.testing.assert_allclose(getattr(exact, M), getattr(fd, M), atol=2e-6)
    assert exact.input_labels == ["v1"] and exact.name == fd.name
    resp = control.input_output_response(sysio, np.array([0.0, 0.5]), np.array([[0.7, 0.7]]), x0)
    assert resp.outputs.shape == (4, 2)


def _linear_rom_of(truth: MechanicalSystem, K, C, A):
    """The linear system M = I, K, C in coordinates z = A q, as a ROM with encoder and decoder."""
    Ai = np.linalg.inv(A)
    return MechanicalSystem(
        name="linear-rom",
        m=truth.m,
        n=truth.n,
        mass=lambda z: ca.DM(Ai.T @ Ai),
        potential=lambda z: 0.5 * ca.dot(z, ca.mtimes(ca.DM(Ai.T @ K @ Ai), z)),
        damping=ConstantDamping(Ai.T @ C @ Ai),
        encoder=lambda q: ca.mtimes(ca.DM(A), q),
        decoder=lambda z: ca.mtimes(ca.DM(Ai), z),
        coordinate_names=tuple(f"z{i + 1}" for i in range(truth.m)),
        physical_names=truth.coordinate_names,
    )


def test_rom_of_a_linear_system_recovers_its_frequencies_and_damping():
    truth = duffing_chain(5, alpha=0.0)
    K, C = chain_matrix(5, 1.0), chain_matrix(5, 0.9)
    A = np.eye(5) + 0.3 * RNG.normal(size=(5, 5))
    rom = _linear_rom_of(truth, K, C, A)
    (eq_rom,) = equilibria(rom, region=(-3, 3), starts=8)
    (eq_true,) = equilibria(truth, starts=8)
    np.testing.assert_allclose(eq_rom.q, 0, atol=1e-12)
    ss_rom, _ = linearize(rom, eq_rom.x)
    ss_true, _ = linearize(truth, eq_true.x)
    m_rom, m_true = modes(ss_rom), modes(ss_true)
    np.testing.assert_allclose(m_rom.wn, m_true.wn, rtol=1e-10)
    np.testing.assert_allclose(m_rom.zeta, m_true.zeta, rtol=1e-10)
    # closed form for K = tridiag(-1, 2, -1): wn = 2 sin(k pi / (2 (n + 1))); C = 0.9 K: zeta = 0.45 wn
    k = np.arange(1, 6)
    wn = 2 * np.sin(k * np.pi / 12)
    np.testing.assert_allclose(m_true.wn, wn, rtol=1e-12)
    np.testing.assert_allclose(m_true.zeta, 0.45 * wn, rtol=1e-12)
    # outputs are physical: the ROM's transfer function from F_q5 to q5 equals the truth's
    w = np.array([0.3, 1.0, 2.0])
    np.testing.assert_allclose(ss_rom(1j * w)[4, 4], ss_true(1j * w)[4, 4], rtol=1e-10)


# --------------------------------------------------------------------------- comparison and CLI
def test_compare_a_linear_rom_with_its_truth_by_number(tmp_path):
    from llnn_sym.compare import compare, energy_grids, format_comparison, plot_energy_contours

    truth = duffing_chain(3, alpha=0.0)
    K, C = chain_matrix(3, 1.0), chain_matrix(3, 0.9)
    rom = _linear_rom_of(truth, K, C, np.eye(3) + 0.3 * RNG.normal(size=(3, 3)))
    result = compare(rom, truth, rom_region=(-5, 5), starts=4)
    (match,) = result.matches
    assert match.distance < 1e-10 and not result.unmatched
    np.testing.assert_allclose(match.rom_modes.wn, match.truth_modes.wn, rtol=1e-10)
    assert "modes at equilibrium 0" in format_comparison(result)
    grids = energy_grids(rom, truth, resolution=11)
    assert [g.dofs for g in grids] == [(0, 1), (1, 2)]
    assert max(g.relative_rms(w) for g in grids for w in "VT") < 1e-10
    plot_energy_contours(grids, "V", tmp_path / "v.png")
    assert (tmp_path / "v.png").stat().st_size > 1000
    # a different system is seen as different
    other = energy_grids(two_dof(L0x=1.2), two_dof(), resolution=11)[0]
    assert other.relative_rms("V") > 0.05 and other.relative_rms("T") < 1e-12


def test_relative_errors_are_algorithm_2_step_20():
    from llnn_sym.compare import relative_errors
    from llnn_sym.integrate import Trajectory

    t = np.linspace(0, 1, 5)
    ref_y = np.c_[np.sin(t) + 1, np.cos(t)]
    ref = Trajectory(t, ref_y, ref_y, np.zeros((5, 1)))
    traj = Trajectory(t, ref_y * [1.1, 0.5], ref_y * [1.1, 0.5], np.zeros((5, 1)))
    e_q, e_qd = relative_errors(traj, ref)
    np.testing.assert_allclose([e_q[0], e_qd[0]], [0.1, 0.5])


def _json_of(capsys, argv):
    import json

    from llnn_sym.cli import main

    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_equilibria_linearize_simulate_compare(capsys, tmp_path):
    eqs = _json_of(capsys, ["equilibria", "truth:two-dof", "--json"])
    assert [e["stability"] for e in eqs] == ["stable", "stable", "saddle", "saddle", "saddle"]
    assert set(eqs[0]) == {"q", "z", "stability", "V"}
    lin = _json_of(capsys, ["linearize", "truth:five-dof", "--at", "0", "--inputs", "5", "--json"])
    np.testing.assert_allclose(np.array(lin["A"])[5:, :5], -chain_matrix(5, 1.0), atol=1e-14)
    assert lin["inputs"] == ["F_q5"]
    sim = _json_of(capsys, ["simulate", "truth:two-dof", "--case", "paper", "--truth", "two-dof",
                            "--dt", "0.1", "--json"])
    assert len(sim["t"]) == 101 and max(sim["e_q"] + sim["e_qdot"]) < 1e-12
    np.testing.assert_allclose(sim["y"][0], [0.3, 0.4, 0, 0])
    case = tmp_path / "case.npz"
    np.savez(case, t=np.linspace(0, 1, 11), f=np.ones((11, 2)), q0=np.zeros(2))
    sim = _json_of(capsys, ["simulate", "truth:two-dof", "--case", str(case), "--json"])
    assert sim["y"][-1][0] > 0
    from llnn_sym.cli import main

    assert main(["compare", "truth:two-dof", "--truth", "two-dof", "--out", str(tmp_path / "c")]) == 0
    assert {p.name for p in (tmp_path / "c").iterdir()} == {
        "comparison.txt", "comparison.json", "energy_V.png", "energy_T.png"}
    assert main(["linearize", "truth:two-dof", "--at", "7"]) == 2
    assert "two-dof has 5 equilibria" in capsys.readouterr().err


# --------------------------------------------------------------------------- a learned ROM
def _tiny_run_folder(path, n=2, m=2):
    """A run folder with random weights in the layout of training.model (no torch needed)."""
    from llnn_sym.architecture import ModelConfig
    from llnn_sym.rom import write_random_run

    cfg = ModelConfig(n=n, m=m, encoder_width=8, decoder_width=8, potential_depth=1,
                      potential_width=8, kinetic_width=8)
    return write_random_run(path, cfg, seed=3, q_shift=[-0.4, -0.3], q_scale=[0.5, 0.6])


def test_rom_run_folder_equilibria_and_exact_linearization(tmp_path, capsys):
    pytest.importorskip("llnn_sym.rom")
    from llnn_sym.specs import load_model

    rom = load_model(_tiny_run_folder(tmp_path / "run"))
    np.testing.assert_allclose(rom.params["q_scale"], [0.5, 0.6])
    lo, hi = default_region(rom)
    z_data = np.array(rom.encode_function([-0.4, -0.3]), float).ravel()
    assert np.all(lo < z_data) and np.all(z_data < hi)
    # a force that makes a chosen latent point an equilibrium, from finite differences:
    # grad V(z*) = J_dec(z*)^T u
    z_star = z_data + [0.05, -0.1]
    grad = fd_gradient(lambda z: float(rom.potential_function(z)), z_star)
    J_dec = fd_jacobian(lambda z: np.array(rom.decode_function(z), float).ravel(), z_star)
    u_star = np.linalg.solve(J_dec.T, grad)
    found = equilibria(rom, u=u_star, starts=16)
    assert min(np.max(np.abs(e.z - z_star)) for e in found) < 1e-6
    for e in found:
        np.testing.assert_allclose(e.q, np.array(rom.decode_function(e.z), float).ravel())
        balance = fd_gradient(lambda z: float(rom.potential_function(z)), e.z)
        J = fd_jacobian(lambda z: np.array(rom.decode_function(z), float).ravel(), e.z)
        np.testing.assert_allclose(balance, J.T @ u_star, atol=1e-6)
    x0, u0 = np.r_[z_data, 0.3, -0.2], np.array([0.2, -0.1])
    ss, _ = linearize(rom, x0, u0)
    f = lambda x, u: np.array(rom.ode(x, u), float).ravel()  # noqa: E731
    np.testing.assert_allclose(ss.A, fd_jacobian(lambda x: f(x, u0), x0, 1e-6), atol=1e-6)
    np.testing.assert_allclose(ss.B, fd_jacobian(lambda u: f(x0, u), u0, 1e-6), atol=1e-6)
    g = lambda x: np.array(rom.output(x), float).ravel()  # noqa: E731
    np.testing.assert_allclose(ss.C, fd_jacobian(g, x0, 1e-6), atol=1e-6)
    force = [repr(float(v)) for v in u_star]
    eqs = _json_of(capsys, ["equilibria", str(tmp_path / "run"), "--starts", "16", "--force", *force, "--json"])
    assert len(eqs) == len(found)


def test_rom_folder_spec_loads_and_analyses_like_its_run(tmp_path):
    rom_module = pytest.importorskip("llnn_sym.rom")
    import json
    import shutil

    from llnn_sym.rom_folder import sealed
    from llnn_sym.specs import load_model

    run = _tiny_run_folder(tmp_path / "run")
    from_run = load_model(run)
    folder = tmp_path / "rom"  # the layout of `llnn export`, written without torch
    folder.mkdir()
    shutil.copy(run / "model.safetensors", folder)
    for name, f in rom_module.rom_functions(from_run).items():
        f.save(str(folder / f"{name}.casadi"))
    files = {p.name: rom_module.file_sha256(p) for p in folder.iterdir()}
    meta = dict(n=2, m=2, alpha=0.1, beta=0.05, kinetic="structured", files=files,
                model=rom_module.read_model_config(run).to_dict(), q_shift=[-0.4, -0.3], q_scale=[0.5, 0.6])
    (folder / "rom.json").write_text(json.dumps(sealed(meta)))
    from_folder = load_model(folder)
    np.testing.assert_allclose(from_folder.params["q_scale"], [0.5, 0.6])
    for a, b in zip(default_region(from_folder), default_region(from_run)):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    x0 = np.array([0.1, -0.2, 0.3, 0.1])
    A_run = linearize(from_run, x0, [0.2, 0.1])[0].A
    np.testing.assert_allclose(linearize(from_folder, x0, [0.2, 0.1])[0].A, A_run, rtol=1e-10, atol=1e-12)


def test_large_structures_linearize_from_sparse_matrices_like_the_symbolic_jacobian():
    import scipy.sparse.linalg

    import llnn_sym.linearize as lin
    from llnn_sym import get_system
    from llnn_sym.structural import ConstantMassForm

    beam = get_system("beam-34")  # n = 99: under the threshold, linearize takes the symbolic path
    assert lin.structural_form(beam) is None
    rng = np.random.default_rng(0)
    x = np.concatenate([1e-3 * rng.standard_normal(beam.n), rng.standard_normal(beam.n)])
    Bu = np.eye(beam.n)[:, [10, 40]]
    exact, _ = linearize(beam, x, input_matrix=Bu)
    form = ConstantMassForm.from_system(beam)
    ours = lin._structural_matrices(form, scipy.sparse.linalg.splu(form.M.tocsc()), x, Bu)
    for mine, ref in zip(ours, (exact.A, exact.B, exact.C, exact.D)):
        assert np.abs(mine - ref).max() <= 1e-9 * max(np.abs(ref).max(), 1.0)
    big = get_system("beam-40")  # n = 117: the sparse path, frequencies = the FE eigenproblem's
    assert lin.structural_form(big) is not None and lin.structural_form(get_system("five-dof")) is None
    wn = modes(linearize(big, np.zeros(2 * big.n))[0]).wn[:3]
    assert np.allclose(wn, ConstantMassForm.from_system(big).modes(3)[0], rtol=1e-6)  # eig of a stiff A
