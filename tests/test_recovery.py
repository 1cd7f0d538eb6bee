"""llnn_sym.recovery: the static correction against the modal expansion of the FE model's flexibility."""
import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from llnn_sym.galerkin import galerkin_rom
from llnn_sym.pod import PODBasis
from llnn_sym.recovery import StaticCorrection
from llnn_sym.structural import ConstantMassForm
from llnn_sym.systems import get_system

M_KEPT = 4


@pytest.fixture(scope="module")
def beam():
    truth = get_system("beam-17")
    form = ConstantMassForm.from_system(truth)
    omega2, phi = scipy.linalg.eigh(form.linear_stiffness.toarray(), form.M.toarray())  # mass-normalized
    basis = np.linalg.qr(phi[:, :M_KEPT] @ np.random.default_rng(0).normal(size=(M_KEPT, M_KEPT)))[0]
    rom = galerkin_rom(truth, PODBasis(basis, np.ones(M_KEPT), np.zeros(truth.n)))
    return truth, rom, omega2, phi, StaticCorrection(truth, rom)


def test_the_correction_is_the_flexibility_of_the_modes_left_out(beam):
    """R = sum over the left-out modes of phi_k phi_k^T / omega_k^2 (any basis of the kept modes' span)."""
    truth, rom, omega2, phi, correct = beam
    left_out = phi[:, M_KEPT:]
    f = np.random.default_rng(1).normal(size=(3, truth.n))
    want = (left_out @ ((left_out.T @ f.T) / omega2[M_KEPT:, None])).T
    np.testing.assert_allclose(correct(f), want, rtol=0, atol=1e-9 * np.abs(want).max())
    assert correct(f[0]).shape == (truth.n,)


def test_the_rom_with_it_has_the_exact_linear_static_deflection(beam):
    """decode(z_s) + R f = K0^-1 f, z_s the ROM's own static solution K_rom(0)^-1 (J0^T f); a load
    whose static deflection the ROM holds is not corrected."""
    truth, rom, omega2, phi, correct = beam
    form = ConstantMassForm.from_system(truth)
    f = np.random.default_rng(2).normal(size=truth.n)
    K_rom = np.array(rom.stiffness_function(np.zeros(rom.m)))
    z_s = np.linalg.solve(K_rom, correct.J0.T @ f)
    decode = ca.Function("d", [z := ca.SX.sym("z", rom.m)], [rom.decoder(z)])
    q = np.array(decode(z_s)).ravel() + correct(f)
    exact = np.linalg.solve(form.linear_stiffness.toarray(), f)
    np.testing.assert_allclose(q, exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    held = form.linear_stiffness @ (correct.J0 @ np.ones(rom.m))
    assert np.abs(correct(held)).max() < 1e-10 * np.abs(correct.J0).max()


def test_it_needs_a_rom_of_that_model(beam):
    truth, rom, *_ = beam
    with pytest.raises(ValueError, match="not a ROM"):
        StaticCorrection(truth, truth)
    with pytest.raises(ValueError, match="n = 48 physical DOFs"):
        StaticCorrection(get_system("beam-5"), rom)


def test_llnn_simulate_adds_it_to_a_roms_displacements(capsys):
    """--static-correction: q of the ROM plus R f of the system its folder records, at every sample;
    a full-order model is refused."""
    import json

    from llnn_sym.cli import main as llnn
    from llnn_sym.specs import load_model

    argv = ["simulate", "pretrained:five-dof", "--force", "5=0.3*sin(0.5*t)", "--t-end", "2", "--json"]
    assert llnn(argv) == 0
    plain = np.array(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["y"])
    assert llnn(argv + ["--static-correction"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    fixed = np.array(json.loads(lines[-1])["y"])
    assert any("static correction R f of truth:five-dof" in line for line in lines)
    t = np.linspace(0, 2, 201)
    u = np.zeros((t.size, 5))
    u[:, 4] = 0.3 * np.sin(0.5 * t)
    R_f = StaticCorrection(get_system("five-dof"), load_model("pretrained:five-dof"))(u)
    assert np.abs(R_f).max() > 1e-5
    np.testing.assert_allclose(fixed[:, :5] - plain[:, :5], R_f, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fixed[:, 5:], plain[:, 5:])  # velocities as simulated
    assert llnn(["simulate", "truth:five-dof", "--force", "5=1", "--t-end", "1", "--static-correction"]) == 2
    assert "is a full-order model" in capsys.readouterr().err


def test_the_static_correction_never_runs_a_user_file_a_folder_records(tmp_path, capsys):
    """A run folder whose config records a user system file: --static-correction without --truth
    refuses to import it (a folder runs no code), as --truth's own check does."""
    import shutil

    from llnn_sym.cli import main as llnn
    from llnn_sym.specs import PRETRAINED_DIR

    run = tmp_path / "run"
    shutil.copytree(PRETRAINED_DIR / "five-dof", run)
    marker = tmp_path / "ran"
    (tmp_path / "evil.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    config = (run / "config.toml").read_text()
    (run / "config.toml").write_text(config.replace('system = "five-dof"', f'system = "{tmp_path / "evil.py"}:make"'))
    code = llnn(["simulate", str(run), "--force", "5=0.1", "--t-end", "0.1", "--static-correction"])
    err = capsys.readouterr().err
    assert code == 2 and not marker.exists(), err
    assert "running that file is your decision" in err
