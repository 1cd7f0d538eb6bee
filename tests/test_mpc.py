"""MPC on the true plant: truth-model MPC reaches the target, bounds hold, failures fall back,
the LQR terminal cost is the Riccati solution, the compiled NLP agrees, and the do-mpc and
acados adapters describe the same dynamics."""
import dataclasses
import warnings

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from export.codegen import find_compiler
from llnn_sym import ConstantDamping, MechanicalSystem, UserError, five_dof, two_dof
from llnn_sym.adapters import acados_model_expressions, to_do_mpc_model
from llnn_sym.closed_loop import MultiSine, run_closed_loop, run_scenario
from llnn_sym.integrate import simulate
from llnn_sym.mpc import MPC, MPCSettings

RNG = np.random.default_rng(1)
A_MAP = np.array([[2.0, 0.5], [0.0, 1.0]])
SNAP = dict(horizon=30, period=0.1, Q=(10.0, 10.0, 1.0, 1.0), R=0.1, u_min=-2.0, u_max=2.0)


def mapped_two_dof(sym="SX"):
    """The true two-dof in other coordinates y = A q: a model with a real encoder/decoder."""
    base, A = two_dof(), A_MAP
    return MechanicalSystem(
        name="mapped-two-dof", m=2, n=2, sym=sym,
        potential=lambda q: base.potential(ca.mtimes(A, q)),
        mass=lambda q: ca.DM(A.T @ A),
        damping=ConstantDamping(A.T @ np.diag([0.1, 0.1]) @ A),
        encoder=lambda y: ca.mtimes(np.linalg.inv(A), y),
        decoder=lambda q: ca.mtimes(A, q),
    )


def test_truth_mpc_snaps_through_to_the_other_well_within_bounds():
    result, summary = run_scenario(two_dof(), "snap-through", steps=80)
    assert summary["failed_solves"] == 0
    np.testing.assert_allclose(summary["final_q"], [-1, -1], atol=2e-3)
    assert np.all(np.abs(result.u) <= 2.0) and summary["max_abs_u"] > 1.0  # saturates, never exceeds
    assert summary["real_time_factor"] < 0.5
    # the record is the TRUE plant under the applied inputs: re-simulate independently
    replay = simulate(two_dof(), t=result.t, y0=(np.zeros(2), np.zeros(2)),
                      u=np.vstack([result.force, result.force[-1:]]))
    np.testing.assert_allclose(replay.y, result.y, atol=1e-6)


@pytest.mark.parametrize("cost", ["physical", "latent"])
def test_mpc_on_a_model_with_encoder_decoder_controls_the_true_plant(cost):
    """Lift (encoder + Jacobian) of the measured state and the decoded cost are exercised."""
    model = mapped_two_dof("MX")
    Q = SNAP["Q"] if cost == "physical" else 10.0
    mpc = MPC(model, MPCSettings(**{**SNAP, "Q": Q, "cost": cost}), [-1.0, -1.0])
    np.testing.assert_allclose(np.array(mpc.model.lift([-1.0, -1.0], [0, 0])).ravel(), np.r_[np.linalg.solve(A_MAP, [-1, -1]), 0, 0])
    result = run_closed_loop(mpc, two_dof(), [0.0, 0.0], steps=80)
    assert not np.any(~result.success)
    np.testing.assert_allclose(result.q[-1], [-1, -1], atol=5e-3)
    assert np.all(np.abs(result.u) <= 2.0)


def test_multisine_force_symbolic_and_sampled_is_the_sum_of_sines():
    """MultiSine's one sum: the symbolic force (ca.sin), a float time and the sampled force (np.sin)."""
    push = MultiSine(amplitudes=(0.5, -2.0), frequencies=(3.0, 0.7), phases=(0.1, 2.0), load=(1.0, -0.5, 0.0))
    t = np.array([0.0, 0.4, 1.3])
    want = (0.5 * np.sin(3.0 * t + 0.1) - 2.0 * np.sin(0.7 * t + 2.0))[:, None] * [1.0, -0.5, 0.0]
    np.testing.assert_allclose(push.samples(t, 3), want, rtol=1e-15, atol=1e-15)
    tau = ca.MX.sym("t")
    symbolic = ca.Function("f", [tau], [push.force(tau, 3)])
    for k, tk in enumerate(t):
        np.testing.assert_allclose(np.array(symbolic(tk)).ravel(), want[k], rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(push.signal(tk), want[k, 0], rtol=1e-15)


def test_failed_solves_are_reported_and_the_loop_goes_on_with_the_fallback():
    plant = two_dof()
    # max_iter = 1: every solve fails; "zero" leaves the plant at rest
    mpc = MPC(plant, MPCSettings(**SNAP, max_iter=1), [-1.0, -1.0])
    result = run_closed_loop(mpc, plant, [0.0, 0.0], steps=5, fallback="zero")
    assert result.summary()["failed_solves"] == 5
    assert set(result.status) == {"Maximum_Iterations_Exceeded"}
    np.testing.assert_array_equal(result.u, 0.0)
    np.testing.assert_allclose(result.y, 0.0, atol=1e-12)
    # a state bound that an unmeasured push of 4 > |u|max makes infeasible: "hold" repeats the last input
    mpc = MPC(plant, MPCSettings(**{**SNAP, "y_max": (0.3, np.inf, np.inf, np.inf)}), [0.0, 0.0])
    push = MultiSine(dof=0, amplitudes=(4.0,), frequencies=(0.0,), phases=(np.pi / 2,))
    result = run_closed_loop(mpc, plant, [0.0, 0.0], steps=30, disturbance=push, fallback="hold")
    failed = np.flatnonzero(~result.success)
    assert result.success[0] and failed.size > 0
    for k in failed:
        np.testing.assert_array_equal(result.u[k], result.u[k - 1])
    assert result.q[-1, 0] > 0.3  # the push wins, as it must; the loop ran to the end
    assert len(result.status) == 30


def test_lqr_terminal_cost_is_the_riccati_solution_and_gives_the_lqr_law_near_the_target():
    plant = two_dof()
    s = MPCSettings(horizon=3, period=0.1, Q=(10.0, 10.0, 1.0, 1.0), R=0.1)
    mpc = MPC(plant, s, [-1.0, -1.0])
    x_ref = np.array([-1.0, -1.0, 0.0, 0.0])
    h = 1e-6  # finite-difference linearization of the discrete model, independent of CasADi AD
    F = lambda x, u: np.array(mpc.discrete(x, u), float).ravel()  # noqa: E731
    A = np.column_stack([(F(x_ref + h * e, np.zeros(2)) - F(x_ref - h * e, np.zeros(2))) / (2 * h) for e in np.eye(4)])
    B = np.column_stack([(F(x_ref, h * e) - F(x_ref, -h * e)) / (2 * h) for e in np.eye(2)])
    Qx, R = np.diag(s.Q), 0.1 * np.eye(2)
    P = scipy.linalg.solve_discrete_are(A, B, Qx, R)
    np.testing.assert_allclose(mpc.terminal_weight, P, rtol=1e-5, atol=1e-9)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    dx = 1e-4 * RNG.normal(size=4)
    sol = mpc.solve(x_ref + dx)
    np.testing.assert_allclose(sol.u, -K @ dx, rtol=2e-3, atol=1e-9)


def test_compiled_nlp_limited_memory_and_warm_start_agree_with_the_default():
    plant = two_dof()
    x0 = np.array([0.2, -0.1, 0.0, 0.3])
    s = MPCSettings(**{**SNAP, "horizon": 8})
    ref = MPC(plant, s, [-1.0, -1.0]).solve(x0)
    assert ref.success
    for opts, tol in ((dict(codegen="c"), 1e-6), (dict(expand=True), 1e-6),
                      (dict(hessian="limited-memory", max_iter=500), 2e-3),
                      (dict(hessian="gauss-newton"), 1e-3), (dict(hessian="gauss-newton", codegen="c"), 1e-3)):
        other = MPC(plant, MPCSettings(**{**SNAP, "horizon": 8, **opts}), [-1.0, -1.0]).solve(x0)
        assert other.success, opts
        np.testing.assert_allclose(other.U, ref.U, atol=tol, err_msg=str(opts))
    mpc = MPC(plant, s, [-1.0, -1.0])
    first = mpc.solve(x0)
    warm = mpc.solve(x0)  # warm-started from the shifted plan: same optimum
    mpc.reset()
    cold = mpc.solve(x0)
    np.testing.assert_allclose(warm.U, first.U, atol=1e-3)  # same optimum to the IPOPT tolerance
    np.testing.assert_allclose(cold.U, first.U, atol=1e-8)


def test_rti_converges_to_the_ipopt_optimum_then_takes_one_step_per_period():
    """A Gauss-Newton SQP fixed point is a KKT point of the NLP: a cold RTI solve must land
    on IPOPT's optimum (exact Hessians); warm solves are single steps; compiled C agrees."""
    plant = two_dof()
    x0 = np.array([0.2, -0.1, 0.0, 0.3])
    base = {**SNAP, "horizon": 8, "tol": 1e-10}
    ref = MPC(plant, MPCSettings(**base), [-1.0, -1.0]).solve(x0)
    assert ref.success
    settings = MPCSettings(**base, method="rti", hessian="gauss-newton")
    mpc = MPC(plant, settings, [-1.0, -1.0])
    cold = mpc.solve(x0)
    assert cold.success and cold.status == "converged" and cold.iterations > 2
    np.testing.assert_allclose(cold.U, ref.U, atol=1e-6)
    np.testing.assert_allclose(cold.cost, ref.cost, rtol=1e-8)
    x1 = np.array(mpc.discrete(x0, cold.u), float).ravel()  # the plan's own next state
    warm = mpc.solve(x1)
    assert warm.success and warm.status == "rti step" and warm.iterations == 1
    # one Gauss-Newton step contracts the shifted plan's distance to the new optimum
    optimum = MPC(plant, settings, [-1.0, -1.0]).solve(x1)
    shifted = np.vstack([cold.U[1:], cold.U[-1:]])
    assert np.abs(warm.U - optimum.U).max() < 1e-3 * np.abs(shifted - optimum.U).max()
    compiled = MPC(plant, dataclasses.replace(settings, codegen="c"), [-1.0, -1.0]).solve(x0)
    assert compiled.iterations == cold.iterations
    np.testing.assert_allclose(compiled.U, cold.U, atol=1e-9)
    assert np.all(np.abs(cold.U) <= 2.0 + 1e-9)


def test_rti_cold_start_that_does_not_converge_is_a_failed_solve_with_fallback():
    plant = two_dof()
    mpc = MPC(plant, MPCSettings(**SNAP, method="rti", hessian="gauss-newton", max_iter=1), [-1.0, -1.0])
    result = run_closed_loop(mpc, plant, [0.0, 0.0], steps=3, fallback="zero")
    assert set(result.status) == {"not converged in max_iter = 1 steps"}
    assert result.summary()["failed_solves"] == 3
    np.testing.assert_array_equal(result.u, 0.0)
    # a model that returns NaN: a failed solve, not a NaN input
    x, v = ca.MX.sym("x", 4), ca.MX.sym("u", 2)
    nan_model = ca.Function("F", [x, v], [x + ca.sqrt(-1 - ca.sumsqr(v))])
    sol = MPC(plant, MPCSettings(**SNAP, method="rti", hessian="gauss-newton", terminal="stage"), [-1.0, -1.0],
              discrete=nan_model).solve(np.zeros(4))
    assert not sol.success and sol.status.startswith(("QP failed", "solver error")), sol.status
    # the infeasible state bound of the IPOPT test: failed QPs, "hold" repeats the last input
    settings = MPCSettings(**{**SNAP, "y_max": (0.3, np.inf, np.inf, np.inf)}, method="rti", hessian="gauss-newton")
    push = MultiSine(dof=0, amplitudes=(4.0,), frequencies=(0.0,), phases=(np.pi / 2,))
    result = run_closed_loop(MPC(plant, settings, [0.0, 0.0]), plant, [0.0, 0.0], steps=30, disturbance=push)
    failed = np.flatnonzero(~result.success)
    assert result.success[0] and failed.size > 0
    assert all(result.status[k].startswith("QP failed") for k in failed)
    for k in failed:
        np.testing.assert_array_equal(result.u[k], result.u[k - 1])


BOUNDED = dict(horizon=10, period=0.3, substeps=4, Q=(10.0, 10.0, 1.0, 1.0), R=0.1, u_min=-2.0, u_max=2.0,
               y_min=(-0.5, -0.5, -10.0, -10.0), tol=1e-10)


def test_rti_keeps_state_bounds_at_ipopts_constrained_optimum():
    """Issue 15 item 3: q >= -0.5 on the way to (-1, -1). The bound is active, so the
    unconstrained optimum (q1 down to -0.62) differs; the RTI must land on IPOPT's."""
    plant, x0 = two_dof(), np.zeros(4)
    ref = MPC(plant, MPCSettings(**BOUNDED), [-1.0, -1.0]).solve(x0)
    assert ref.success and ref.X[:, :2].min() == pytest.approx(-0.5, abs=1e-7)
    mpc = MPC(plant, MPCSettings(**BOUNDED, method="rti", hessian="gauss-newton"), [-1.0, -1.0])
    cold = mpc.solve(x0)
    assert cold.status == "converged", cold.status
    np.testing.assert_allclose(cold.X, ref.X, atol=1e-6)
    np.testing.assert_allclose(cold.U, ref.U, atol=1e-6)
    assert cold.X[:, :2].min() >= -0.5 - 1e-9
    result = run_closed_loop(mpc, plant, [0.0, 0.0], steps=20)
    assert result.success.all()
    assert result.q.min() >= -0.5 - 1e-6  # cvodes vs the 4-substep rk4 prediction: ~4e-9
    np.testing.assert_allclose(result.q[-1], [-0.5, -0.5], atol=1e-4)


def test_infeasible_or_violated_qp_is_a_failed_rti_solve():
    plant, x0 = two_dof(), np.zeros(4)
    infeasible = {**BOUNDED, "y_min": (0.5, 0.5, -10.0, -10.0), "u_min": -0.1, "u_max": 0.1}
    assert MPC(plant, MPCSettings(**infeasible), [-1.0, -1.0]).solve(x0).status == "Infeasible_Problem_Detected"
    mpc = MPC(plant, MPCSettings(**infeasible, method="rti", hessian="gauss-newton"), [-1.0, -1.0])
    sol = mpc.solve(x0)
    assert not sol.success and sol.status == "QP failed: infeasible"
    result = run_closed_loop(mpc, plant, [0.0, 0.0], steps=3)
    assert not result.success.any()
    np.testing.assert_array_equal(result.u, 0.0)  # "hold" from rest
    # a QP solver that claims success for a step violating the bounds (as qrqp did); the
    # condensed QP's variables are the inputs, the first of which sits at u_min = -2
    mpc = MPC(plant, MPCSettings(**BOUNDED, method="rti", hessian="gauss-newton"), [-1.0, -1.0])
    data, qp, residual = mpc._solver

    class Overshooting:
        def __call__(self, **kw):
            sol = qp(**kw)
            return {**sol, "x": sol["x"] - 0.5}

        def stats(self):
            return qp.stats()

    mpc._solver = (data, Overshooting(), residual)
    sol = mpc.solve(x0)
    assert not sol.success and sol.status.startswith("QP failed: infeasible (violation "), sol.status
    assert float(sol.status.split("violation ")[1].rstrip(")")) >= 0.5 / 2  # u = -2.5, relative to |u_min|


def test_vibration_suppression_cuts_the_rms_of_mass_5():
    result, summary = run_scenario(five_dof(), "vibration-suppression", steps=150)
    assert summary["failed_solves"] == 0
    assert np.all(np.abs(result.u) <= 0.5)
    np.testing.assert_array_equal(result.force[:, :4], 0.0)  # DOF 5 only
    assert summary["rms_controlled"] < 0.6 * summary["rms_uncontrolled"]


@pytest.mark.filterwarnings("ignore::FutureWarning")  # do-mpc calls numpy on casadi values
def test_do_mpc_adapter_runs_a_real_do_mpc_controller():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import do_mpc
    system = mapped_two_dof()
    model = to_do_mpc_model(system, input_matrix=np.eye(2))
    x, u = RNG.normal(size=4) * 0.3, RNG.normal(size=2)
    rhs = ca.Function("rhs", [model.x, model.u], [model._rhs])
    np.testing.assert_allclose(np.array(rhs(x, u)).ravel(), np.array(system.ode(x, u)).ravel(), atol=1e-12)
    mpc = do_mpc.controller.MPC(model)
    mpc.set_param(n_horizon=20, t_step=0.1, store_full_solution=False,
                  nlpsol_opts={"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    err = model.aux["y"] - ca.DM([-1.0, -1.0, 0.0, 0.0])
    mpc.set_objective(lterm=ca.sumsqr(err), mterm=10 * ca.sumsqr(err))
    mpc.set_rterm(u=0.01)
    mpc.bounds["lower", "_u", "u"] = -2.0
    mpc.bounds["upper", "_u", "u"] = 2.0
    mpc.setup()
    x0 = np.array(system.lift([0.0, 0.0], [0.0, 0.0])).reshape(4, 1)
    mpc.x0 = x0
    mpc.set_initial_guess()
    u0 = mpc.make_step(x0)
    assert u0.shape == (2, 1) and np.all(np.abs(u0) <= 2.0 + 1e-6) and np.max(np.abs(u0)) > 0.5


def test_acados_expressions_evaluate_to_the_ode_and_its_implicit_residual():
    system = mapped_two_dof()
    B = np.array([[1.0], [0.5]])
    d = acados_model_expressions(system, input_matrix=B)
    assert d["name"] == "mapped_two_dof"
    assert d["x"].shape == (4, 1) and d["xdot"].shape == (4, 1) and d["u"].shape == (1, 1)
    f_expl = ca.Function("f", [d["x"], d["u"]], [d["f_expl_expr"]])
    f_impl = ca.Function("r", [d["xdot"], d["x"], d["u"]], [d["f_impl_expr"]])
    x, v = RNG.normal(size=4) * 0.3, RNG.normal(size=1)
    xdot = np.array(system.ode(x, B @ v)).ravel()
    np.testing.assert_allclose(np.array(f_expl(x, v)).ravel(), xdot, atol=1e-12)
    np.testing.assert_allclose(np.array(f_impl(xdot, x, v)).ravel(), 0.0, atol=1e-12)
    assert np.linalg.norm(np.array(f_impl(xdot + 0.1, x, v))) > 1e-2


def test_bad_settings_and_shapes_are_user_errors():
    with pytest.raises(UserError, match="input_matrix has shape"):
        MPC(two_dof(), MPCSettings(), [0, 0], input_matrix=np.ones((3, 1)))
    with pytest.raises(UserError, match="hessian"):
        MPCSettings(hessian="bfgs")
    with pytest.raises(UserError, match="Gauss-Newton scheme"):
        MPCSettings(method="rti")  # the default Hessian is exact
    with pytest.raises(UserError, match="substeps must be a positive integer"):
        MPCSettings(substeps=0)
    with pytest.raises(UserError, match="Q has shape"):
        MPC(two_dof(), MPCSettings(Q=(1, 2, 3)), [0, 0])
    with pytest.raises(UserError, match="y_min contains NaN"):
        MPC(two_dof(), MPCSettings(y_min=(np.nan, 0, 0, 0)), [0, 0])
    with pytest.raises(UserError, match="u_max contains NaN"):
        MPC(two_dof(), MPCSettings(u_max=np.nan), [0, 0])
    with pytest.raises(UserError, match="finite"):
        MPC(two_dof(), MPCSettings(Q=np.inf), [0, 0])
    with pytest.raises(UserError, match="unknown scenario"):
        run_scenario(two_dof(), "hover")
    with pytest.raises(UserError, match="n = 5"):
        run_scenario(five_dof(), "snap-through")


def test_cli_prints_the_summary_as_json_last_line_and_plots(tmp_path, capsys):
    import json

    from llnn_sym.cli import main

    png = tmp_path / "snap.png"
    assert main(["mpc", "truth:two-dof", "--scenario", "snap-through", "--steps", "40", "--json",
                 "--plot", str(png)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("final_q", "max_abs_u", "solve_time_median_s", "solve_time_max_s", "control_period_s",
                "steps", "failed_solves", "real_time_factor"):
        assert key in summary
    assert summary["steps"] == 40 and summary["failed_solves"] == 0 and summary["max_abs_u"] <= 2.0
    assert png.stat().st_size > 10_000
    assert main(["mpc", "truth:five-dof", "--scenario", "snap-through"]) == 2  # one-line UserError
    assert "n = 5" in capsys.readouterr().err


def test_mpc_on_a_small_random_rom_runs_the_true_plant_within_bounds():
    """The network ROM path (MX rebuild, latent lift, decoded cost) end to end; a random
    model need not reach the target, but the loop must run and respect the bounds."""
    from llnn_sym.architecture import ModelConfig
    from llnn_sym.rom import rom_from_arrays

    cfg = ModelConfig(n=2, m=2, encoder_width=8, decoder_width=8, potential_depth=1,
                      potential_width=8, kinetic_width=8)
    torch = pytest.importorskip("torch")
    from training.model import LLNN, weight_arrays

    torch.manual_seed(0)
    arrays = weight_arrays(LLNN(cfg).double())  # random weights, the training layout
    rom = rom_from_arrays(cfg, arrays, sym="MX")
    result, summary = run_scenario(rom, "snap-through", steps=5, horizon=8)  # MX kept
    assert summary["model"] == "rom" and summary["steps"] == 5
    assert np.all(np.abs(result.u) <= 2.0)
    assert np.all(np.isfinite(result.y))


@pytest.mark.parametrize("damping, substeps", [("hessian", 1), ("reference", 2)])
def test_rti_batched_shooting_nodes_give_the_one_state_qp_and_step(tmp_path, damping, substeps):
    """The RTI's QP from the batched nodes (one call per RK4 stage, chain rule through the
    stages) equals the QP of the one-state period map and its Jacobian built independently
    here (g and dg/dw by casadi.jacobian of F.map), and so does the step; the fallback for a
    given ``discrete`` (the one-state map) agrees too."""
    from llnn_sym.architecture import ModelConfig
    from llnn_sym.integrate import discretize
    from llnn_sym.rom import read_weights, rom_from_arrays, write_random_run

    cfg = ModelConfig(n=3, m=2, damping=damping, encoder_width=6, decoder_width=6, potential_depth=2,
                      potential_width=8, kinetic_width=8)
    rom = rom_from_arrays(cfg, read_weights(write_random_run(tmp_path / "run", cfg, seed=4)), "MX")
    assert rom.ode_batch is not None
    N, period, B = 5, 0.1, np.array([[1.0], [0.0], [0.5]])
    settings = MPCSettings(horizon=N, period=period, substeps=substeps, R=0.1, u_min=-1.0, u_max=1.0,
                           y_min=-5.0, y_max=5.0, method="rti", hessian="gauss-newton")
    F = discretize(rom, period, "rk4", substeps)
    fast = MPC(rom, settings, [0.1, 0.0, -0.1], input_matrix=B)
    mapped = MPC(rom, settings, [0.1, 0.0, -0.1], input_matrix=B, discrete=F)
    assert fast._batched and not mapped._batched and fast._rows
    # compiled C: the networks' products as columns (the virtual machine's are rows)
    compiled = [MPC(rom, dataclasses.replace(settings, codegen="c"), [0.1, 0.0, -0.1], input_matrix=B)
                ] if damping == "hessian" and find_compiler() else []
    x0 = np.array(rom.lift([0.2, -0.1, 0.1], [0.0, 0.3, -0.2]), float).ravel()
    p = fast._parameters(x0)
    w = np.r_[0.1 * RNG.normal(size=fast._sizes["nx"]) + np.tile(x0, N + 1), 0.5 * RNG.normal(size=N)]

    X, U = ca.MX.sym("X", 4, N + 1), ca.MX.sym("U", 1, N)
    wv = ca.vertcat(ca.vec(X), ca.vec(U))
    g = ca.vertcat(X[:, 0] - x0, ca.vec(F.map(N)(X[:, :-1], ca.mtimes(ca.DM(B), U)) - X[:, 1:]),
                   ca.vec(rom.output.map(N)(X[:, 1:])))
    g_ref, A_ref = (np.array(v, float) for v in ca.Function("ref", [wv], [g, ca.jacobian(g, wv)])(w))
    for mpc in (fast, mapped, *compiled):
        H, grad, g_got, A = (np.array(ca.DM(v), float) for v in mpc._solver[0](w, p))
        np.testing.assert_allclose(g_got, g_ref, rtol=0, atol=1e-12 * np.abs(g_ref).max())
        np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-12 * np.abs(A_ref).max())
    H_map, grad_map = (np.array(ca.DM(v), float) for v in mapped._solver[0](w, p)[:2])
    np.testing.assert_allclose(H, H_map, rtol=0, atol=1e-12 * np.abs(H_map).max())
    np.testing.assert_allclose(grad, grad_map, rtol=0, atol=1e-12 * np.abs(grad_map).max())
    steps = []
    for mpc in (fast, mapped):
        mpc._guess = {"x0": w}
        steps.append(mpc.solve(x0))
    assert steps[0].success and steps[0].status == "rti step"
    np.testing.assert_allclose(steps[0].U, steps[1].U, rtol=0, atol=1e-10)
    np.testing.assert_allclose(steps[0].X, steps[1].X, rtol=0, atol=1e-10)


def test_condensed_rti_qp_has_the_step_of_the_full_qp():
    """The RTI's QP in the inputs alone (states eliminated by the linearized dynamics) gives
    the step of the full QP in states and inputs solved as it is (DAQP), bounds active."""
    from llnn_sym.mpc import _condensed

    plant = two_dof()
    mpc = MPC(plant, MPCSettings(**BOUNDED, method="rti", hessian="gauss-newton"), [-1.0, -1.0])
    x0 = np.array([0.2, -0.1, 0.0, 0.3])
    args = dict(p=mpc._parameters(x0), **mpc._bound_args, **mpc._cold_guess(x0))
    w = args["x0"] + 0.05 * RNG.normal(size=args["x0"].size)
    H, grad, g, A = mpc._solver[0](w, args["p"])
    full = ca.conic("full", "daqp", {"h": ca.Sparsity.dense(*H.shape), "a": ca.Sparsity.dense(*A.shape)})
    ref = np.array(full(h=H, g=grad, a=A, lbx=args["lbx"] - w, ubx=args["ubx"] - w, lba=args["lbg"] - g,
                        uba=args["ubg"] - g)["x"], float).ravel()
    condensed, M, c = _condensed(H, grad, g, A, w, args, mpc._sizes["nx"])
    du = np.array(ca.conic("small", "daqp", {"h": ca.Sparsity.dense(*condensed["h"].shape),
                                             "a": ca.Sparsity.dense(*condensed["a"].shape)})(**condensed)["x"]).ravel()
    assert np.any(np.isclose(np.abs((w + ref)[mpc._sizes["nx"]:]), 2.0))  # an input bound is active
    np.testing.assert_allclose(M @ du + c, ref, rtol=0, atol=1e-8 * np.abs(ref).max())
