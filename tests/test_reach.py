"""benchmarks/reach.py and its parts: the JSON schema, the baselines and the held-out cases."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from llnn_sym.linearize import linearize
from llnn_sym.systems import chain_matrix, get_system

import baselines  # noqa: E402 -- benchmarks/ is on the path (tests/conftest.py)
import held_out  # noqa: E402
import reach  # noqa: E402
CASE_KEYS = {"global_e_q", "worst_active_e_q", "global_e_qdot", "worst_active_e_qdot", "simulate_s", "e_q"}  # e_q: n <= 10


def run_json(capsys, *argv) -> dict:
    assert reach.main(["--quick", "--json", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_quick_json_schema_and_exact_galerkin_at_full_size(capsys):
    out = run_json(capsys, "--systems", "five-dof", "--m", "five-dof=5", "--models", "llnn,pod-galerkin,linear")
    (system,) = out["systems"]
    assert system["system"] == "five-dof" and system["n"] == 5 and system["m"] == 5
    assert set(system["cases"]) == {"out-of-band", "chirp", "static-decay", "modal-decay", "rough-decay"}
    models = {m["model"]: m for m in system["models"]}
    assert list(models) == ["llnn", "pod-galerkin", "linear"]
    for entry in models.values():
        assert {"n", "m", "train_s", "peak_rss_mb"} <= set(entry)
        assert set(entry["cases"]) == set(system["cases"])
        extra = {"static_correction"} if entry["model"] != "linear" else set()  # the chain has a constant mass
        assert all(set(c) == CASE_KEYS | extra for c in entry["cases"].values())
        assert all(len(c["e_q"]) == 5 and max(c["e_q"]) >= c["worst_active_e_q"] for c in entry["cases"].values())
    assert models["llnn"]["peak_rss_mb"] > 50 and models["llnn"]["train_s"] > 0
    galerkin = models["pod-galerkin"]["cases"].values()
    assert max(c["global_e_q"] for c in galerkin) < 1e-5  # r = n: the truth in rotated coordinates
    assert max(c["worst_active_e_q"] for c in galerkin) < 1e-5
    assert models["linear"]["cases"]["static-decay"]["global_e_q"] > 1e-2  # the cubic springs matter
    for floor in [system["own_pod_floor"], models["pod-galerkin"]["details"]["projection"]]:
        assert set(floor) == set(system["cases"]) and max(e["global_e_q"] for e in floor.values()) < 1e-10  # m = n
    for c in [*models["llnn"]["cases"].values(), *galerkin]:  # m = n: no mode is left out, R f = 0
        np.testing.assert_allclose(c["static_correction"]["global_e_q"], c["global_e_q"], rtol=1e-8, atol=1e-12)
    llnn = models["llnn"]["details"]["projection"]  # two epochs: the network autoencoder is not yet an identity
    assert set(llnn) == set(system["cases"]) and all(np.isfinite(e["global_e_q"]) for e in llnn.values())


def test_projection_floors_bound_the_galerkin_rom(capsys):
    out = run_json(capsys, "--systems", "five-dof", "--models", "pod-galerkin")
    (system,) = out["systems"]
    (entry,) = system["models"]
    projection = entry["details"]["projection"]
    for name, case in entry["cases"].items():  # a trajectory in the affine subspace is no closer than
        assert case["global_e_q"] >= projection[name]["global_e_q"] - 1e-12  # the orthogonal projection
        assert 0 < projection[name]["global_e_q"] < 1
    rough = system["own_pod_floor"]["rough-decay"]["global_e_q"]  # its own 4-dim subspace beats the data's
    assert rough < projection["rough-decay"]["global_e_q"]


def test_opinf_is_fitted_and_selected_on_validation(capsys, tmp_path):
    pytest.importorskip("opinf")
    out = run_json(capsys, "--systems", "five-dof", "--models", "opinf", "--plot", str(tmp_path))
    (entry,) = out["systems"][0]["models"]
    assert entry["m"] == 4 and entry["state_dim"] == 8
    selection = entry["details"]["selection"]
    assert {s["structure"] for s in selection} == {"quadratic", "cubic"} and len(selection) == 6
    best = min(selection, key=lambda s: s["validation_global_e_q"])
    assert (best["structure"], best["regularizer"]) == (entry["details"]["structure"], entry["details"]["regularizer"])
    assert entry["details"]["input_rank"] == 1 and entry["details"]["input_dofs"] == [5]  # paper recipe: DOF 5
    assert entry["peak_rss_mb"] > 50 and entry["details"]["rss_at_fork_mb"] > 50  # fitted in a forked child
    assert sorted(p.name for p in tmp_path.iterdir()) == ["five-dof-midspan.png", "five-dof-shapes.png"]
    assert np.isfinite(best["validation_global_e_q"])
    assert all(isinstance(c["global_e_q"], float) for c in entry["cases"].values())  # inf if it blew up


def test_linearized_system_is_the_truths_linearization():
    truth = get_system("five-dof")
    lin = baselines.linearized_system(truth)
    x0 = np.zeros(10)
    np.testing.assert_allclose(linearize(lin, x0)[0].A, linearize(truth, x0)[0].A, atol=1e-12)
    x = np.r_[np.full(5, 0.5), np.zeros(5)]  # away from 0 only the truth has the cubic term
    K = chain_matrix(5, 1.0)
    np.testing.assert_allclose(np.array(lin.ode(x, np.zeros(5))).ravel()[5:], -K @ x[:5], atol=1e-12)


def test_held_out_cases_trace_like_numpy_and_leave_the_training_distribution():
    truth = get_system("five-dof")
    spec = reach.SYSTEMS["five-dof"].held_out
    cases = held_out.held_out_cases(truth, spec, t_end=3.0)
    assert np.abs(cases["static-decay"].q0).max() == pytest.approx(spec.shape_peak)
    K = chain_matrix(5, 1.0)
    np.testing.assert_allclose(K @ cases["static-decay"].q0, np.full(5, (K @ cases["static-decay"].q0)[0]))
    rough = cases["rough-decay"].q0
    assert np.abs(np.diff(np.sign(np.diff(rough)))).sum() > 0  # not monotone: high-mode content
    case = cases["out-of-band"]
    assert np.abs([case.force(t)[4] for t in case.t]).max() > spec.amplitude
    assert np.all([case.force(t)[:4] == 0 for t in case.t[:5]])
    q, _ = reach.cvodes(truth, case)  # the force traced by CasADi
    ode = truth.ode
    ref = solve_ivp(lambda t, x: np.array(ode(x, case.force(t))).ravel(), (0, case.t[-1]), np.zeros(10),
                    t_eval=case.t, method="DOP853", rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(q, ref.y[:5].T, atol=1e-8)


def test_bad_arguments_are_one_line_errors(capsys):
    assert reach.main(["--m", "nope=3"]) == 2
    assert "unknown system 'nope'" in capsys.readouterr().err
    assert reach.main(["--models", "llnn,sindy"]) == 2
    assert "--models" in capsys.readouterr().err


def test_beam_cases_leave_the_modal_recipe_and_the_implicit_truth_matches_cvodes():
    from llnn_sym.systems.beam import beam_of
    from llnn_sym.structural import ConstantMassForm

    truth = get_system("beam-6")  # the beam entries' cases on a tiny mesh
    spec = reach.SYSTEMS["beam-17"]
    rec = spec.held_out.recipe
    cases = spec.held_out.cases(truth, short=True)
    assert set(cases) == {"out-of-band", "quasi-static", "chirp", "static-decay", "modal-decay"}
    beam, w, u = beam_of(truth), beam_of(truth).dofs("w"), beam_of(truth).dofs("u")
    omega, phi = ConstantMassForm.from_system(truth).modes(4)
    T1 = 2 * np.pi / omega[0]
    case = cases["out-of-band"]
    assert case.t[-1] == pytest.approx(2 * T1) and case.dt == pytest.approx(T1 / rec.samples_per_period)
    load = case.force(0.3)
    assert np.allclose(load / np.linalg.norm(load), beam.point_load(0.35) / np.linalg.norm(beam.point_load(0.35)))
    f = np.array([case.force(t) @ phi[:, 0] for t in np.linspace(0, T1, 2001)])  # spectrum above the band
    spectrum = np.abs(np.fft.rfft(f))
    assert np.fft.rfftfreq(f.size, T1 / 2000)[spectrum.argmax()] * 2 * np.pi > rec.band[1] * omega[3]
    chirp = cases["chirp"].force(0.37 * T1)
    assert abs(chirp @ phi[:, 0]) > 0 and abs(chirp @ phi[:, 1]) > 0  # modes 1 and 2 both driven
    static = cases["static-decay"]
    assert np.abs(static.q0[w]).max() == pytest.approx(spec.held_out.static_peak * beam.thickness)
    f_int = np.asarray(truth.tangent_function(static.q0)[0]).ravel()
    assert np.abs(f_int[u]).max() < 1e-8 * np.abs(f_int).max()  # axial DOFs released in balance
    assert np.abs(cases["modal-decay"].qdot0).max() > 0  # training shapes start at rest

    case = cases["static-decay"]
    q, v = reach.BEAM_TRUTH(truth, case)
    q_ref, v_ref = reach.cvodes(truth, case)
    assert np.abs(q[:, w]).max() > 0.5 * beam.thickness
    assert reach.global_error(q_ref, q) < 1e-4 and reach.global_error(v_ref, v) < 1e-3


def test_linearized_beam_stays_sparse_and_integrates_implicitly():
    truth = get_system("beam-6")
    lin = baselines.linearized_system(truth)
    K = lin.tangent_function(np.zeros(truth.n))[1]
    assert K.nnz() < truth.n**2 / 2
    case = reach.SYSTEMS["beam-17"].held_out.cases(truth, short=True)["chirp"]
    q, _ = reach.BEAM_TRUTH(lin, case)
    q_ref, _ = reach.cvodes(lin, case)
    assert reach.global_error(q_ref, q) < 1e-4


def test_in_child_returns_the_result_and_its_peak_memory():
    big = 200  # MB allocated in the child only
    result, peak, start = reach.in_child(lambda: dict(total=float(np.ones(big * 2**17).sum())))
    assert result == dict(total=big * 2**17) and peak > big and start > 0
    with pytest.raises(RuntimeError, match="ZeroDivisionError"):
        reach.in_child(lambda: 1 / 0)


def test_a_config_on_another_recipe_is_refused_unless_the_entry_allows_it():
    from pathlib import Path

    from llnn_sym.errors import UserError
    from training.config import load_config

    cfg = load_config(Path(__file__).parents[1] / "training" / "configs" / "beam_17_m8.toml")
    reach._check_data("config", cfg, reach.SYSTEMS["beam-17"])  # modal-8: the beam's held-out cases apply
    with pytest.raises(UserError, match="need 'five-dof' and recipe 'paper'"):
        reach._check_data("config", cfg, reach.SYSTEMS["five-dof"])
