"""``llnn report``: the numbers on the page against independent computations, figures, MPC input, errors."""
import json
import re

import numpy as np
import pytest

pytest.importorskip("torch")

from llnn_sym import UserError  # noqa: E402
from llnn_sym.cli import main  # noqa: E402
from llnn_sym.compare import compare  # noqa: E402
from llnn_sym.demo import train_short_run  # noqa: E402
from llnn_sym.report import PAPER_ERRORS, read_mpc_summary, validate_paper_case, write_report  # noqa: E402
from llnn_sym.specs import load_model  # noqa: E402

#: a model that trains in a few seconds and stays stable on the paper's case
TINY = ["model.encoder_width=8", "model.decoder_width=8", "model.potential_depth=1",
        "model.potential_width=8", "model.kinetic_width=8", "data.series=4", "train.epochs=30",
        "train.lr=1e-2"]
FAST = dict(starts=8, resolution=21)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return train_short_run(tmp_path_factory.mktemp("tiny") / "run", 20, TINY, progress=False)


@pytest.fixture(scope="module")
def snap_through():
    """A real closed loop (the truth as prediction model, a few periods) and its summary."""
    from llnn_sym.closed_loop import run_scenario

    return run_scenario(load_model("truth:two-dof"), "snap-through", steps=4)


def _images(page: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', page)


def test_validation_errors_agree_with_the_torch_side_algorithm_2(run):
    """cvodes on the CasADi rebuild vs DOP853 on the torch model: two implementations of Algorithm 2."""
    from training.run_folder import load_model as load_torch
    from training.validate import paper_case, validate

    v = validate_paper_case(load_model(run), load_model("truth:two-dof"))
    ref = validate(load_torch(run)[0], "two-dof", paper_case("two-dof"))
    np.testing.assert_allclose(v.e_q, ref.e_q, rtol=1e-4)
    np.testing.assert_allclose(v.e_qdot, ref.e_v, rtol=1e-4)


def test_report_page_figures_and_tables(run, tmp_path, snap_through):
    rom, truth = load_model(run), load_model("truth:two-dof")
    v = validate_paper_case(rom, truth)
    cmp = compare(rom, truth, starts=8)
    path = write_report(run, tmp_path, mpc=snap_through, **FAST)
    page = path.read_text()
    assert path == tmp_path / "report.html" and page.startswith("<!DOCTYPE html>")
    images = _images(page)
    assert set(images) == {"responses.png", "equilibria.png", "energy_V.png", "energy_T.png", "closed_loop.png"}
    for name in images:
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    # the error table: ours, the paper's, and their ratio, row by row
    paper = PAPER_ERRORS["two-dof"]
    for i in range(2):
        row = (f"<td>{v.e_q[i]:.4f}</td><td>{paper['e_q'][i]:.3f}</td>")
        assert row in page
        assert f"{v.e_qdot[i] / paper['e_qdot'][i]:.2f}×" in page
    # one equilibrium row per true equilibrium, plus the ROM's unmatched ones
    section = page[page.index('id="equilibria"'):page.index('id="energies"')]
    table = section[:section.index("</table>")]
    assert table.count("<tr>") - 1 == len(cmp.matches) + len(cmp.unmatched)
    assert table.count("not found") == sum(m.rom is None for m in cmp.matches)
    # the MPC summary of the closed loop
    summary = snap_through[1]
    assert "snap-through" in page and f"{1e3 * summary['solve_time_median_s']:.1f}" in page
    assert "How this report was made" not in page  # no pipeline steps were given


def test_cli_report_with_an_mpc_json_file_and_its_plot(run, tmp_path, capsys):
    plot = tmp_path / "loop.png"
    assert main(["mpc", "truth:two-dof", "--scenario", "snap-through", "--steps", "3", "--json",
                 "--plot", str(plot)]) == 0
    mpc_file = tmp_path / "mpc.json"
    mpc_file.write_text(capsys.readouterr().out)
    summary = read_mpc_summary(mpc_file)
    assert summary["steps"] == 3
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out), "--mpc", str(mpc_file), "--starts", "8",
                 "--resolution", "21"]) == 0
    assert f"wrote {out / 'report.html'}" in capsys.readouterr().out
    assert (out / "closed_loop.png").read_bytes() == plot.read_bytes()
    page = (out / "report.html").read_text()
    final = "(" + ", ".join(f"{x:+.3f}" for x in summary["final_q"]) + ")"
    assert final in page


def test_truth_spec_reports_zero_error_and_every_equilibrium(tmp_path):
    page = write_report("truth:two-dof", tmp_path, **FAST).read_text()
    assert page.count("<td>0.0000</td>") >= 4  # e_q and e_qdot of both DOFs
    assert "not found" not in page and "5 / 5" in page


def test_mpc_file_errors_name_the_file(tmp_path):
    with pytest.raises(UserError, match="missing.json: file does not exist"):
        read_mpc_summary(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("solving...\nnot json\n")
    with pytest.raises(UserError, match=r"bad\.json: the last line is not JSON"):
        read_mpc_summary(bad)
    bad.write_text(json.dumps([1, 2]) + "\n")
    with pytest.raises(UserError, match="with a scenario"):
        read_mpc_summary(bad)


def test_an_mpc_pair_without_a_scenario_is_refused(tmp_path, snap_through):
    result, summary = snap_through
    with pytest.raises(UserError, match="names no scenario"):
        write_report("truth:two-dof", tmp_path, mpc=(result, {k: v for k, v in summary.items() if k != "scenario"}),
                     **FAST)


def test_cli_errors_are_one_line(run, tmp_path, capsys):
    assert main(["report", str(run), "--out", str(tmp_path), "--truth", "five-dof"]) == 2
    assert "--truth five-dof is not the system" in capsys.readouterr().err  # the run's is two-dof
    assert main(["report", "truth:two-dof", "--out", str(tmp_path), "--truth", "five-dof"]) == 2
    assert "--truth five-dof has n = 5, the model has n = 2" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nowhere"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_a_beam_gets_pictures_of_its_deformation_modes_and_static_deflections(tmp_path):
    """On a Galerkin ROM in the span of the first 4 linear modes, whose linear frequencies are the
    FE model's exactly (an invariant subspace), and which locks under large deflections."""
    from llnn_sym import get_system
    from llnn_sym.galerkin import galerkin_rom
    from llnn_sym.pod import PODBasis
    from llnn_sym.structural import ConstantMassForm
    from llnn_sym.structure_report import STATIC_LEVELS, beam_cases, static_path, unit_load
    from llnn_sym.systems.beam import beam_of

    truth = get_system("beam-10")
    omega, phi = ConstantMassForm.from_system(truth).modes(4)
    basis = np.linalg.qr(phi)[0]
    rom = galerkin_rom(truth, PODBasis(basis, np.ones(4), np.zeros(truth.n)), name="modal-4")
    page = write_report(rom, tmp_path, truth="beam-10").read_text()
    assert (tmp_path / "beam_release.png").is_file() and (tmp_path / "beam_two-tone.png").is_file()
    assert "validation on" not in page.lower() and "Potential energy" not in page  # the beam's sections only
    section = page[page.index('id="beam"'):]
    ratios = [float(x) for x in re.findall(r"<td>([+-]\d+\.\d+)%</td>", section)]
    assert len(ratios) == 4 and max(map(abs, ratios)) < 1e-3  # ROM / FE - 1, in percent
    assert section.count("× linear h") == len(STATIC_LEVELS)
    beam, form = beam_of(truth), ConstantMassForm.from_system(truth)
    P = unit_load(beam, form)
    # the static correction's columns (a ROM: its columns + R f): nothing added without a load
    # (release), the point loads' deflection the 4 modes miss otherwise (static field errors fall)
    rows = {r[0]: [float(x) for x in re.findall(r"<td>(\d+\.\d+)</td>", r[1])]
            for r in re.findall(r'<tr><td class="l">([^<]*)</td>(.*?)</tr>', section, re.S)}
    assert rows["release"][:2] == rows["release"][2:] and rows["two-tone"][:2] != rows["two-tone"][2:]
    static = [rows[f"{level * P:.3g}"] for level in STATIC_LEVELS]  # peak FE, peak ROM, field e, + R f
    assert all(len(r) == 4 and r[3] < r[2] for r in static), static
    cases = beam_cases(beam, form, P, static_path(truth, P * beam.point_load(0.5), [2.0])[0])
    assert [c.name for c in cases] == ["release", "two-tone"] and np.abs(cases[0].q0).max() > 0
