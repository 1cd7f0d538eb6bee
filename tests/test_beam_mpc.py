"""MPC on a true finite-element plant: the generalized-alpha plant step and the beam-vibration scenario."""
import numpy as np
import pytest

from llnn_sym.closed_loop import (MultiSine, free_response, get_scenario, implicit_substeps, plant_step,
                                  run_scenario, structural_form)
from llnn_sym.errors import UserError
from llnn_sym.integrate import simulate
from llnn_sym.systems import get_system
from llnn_sym.systems.beam import beam_of

PERIOD = 0.01


@pytest.fixture(scope="module")
def beam40():
    plant = get_system("beam-40")  # n = 117 >= 100: a structural plant
    beam = beam_of(plant)
    push = MultiSine(amplitudes=(0.15, 0.1), frequencies=(31.0, 88.0), phases=(0.0, 1.0),
                     load=tuple(beam.point_load(0.35)))
    return plant, beam, push


def test_structural_plant_step_agrees_with_cvodes(beam40):
    plant, beam, push = beam40
    form = structural_form(plant)
    assert form is not None and structural_form(get_system("five-dof")) is None
    assert implicit_substeps(form, PERIOD) == 84  # T1 = 0.191 s: steps of T1 / 1600
    with pytest.raises(UserError, match=r"O\(n\^3\)"):  # a full FE model does not predict
        run_scenario(plant, "beam-vibration")
    n, mid = plant.n, int(beam.dofs("w")[19])  # node 20, x = L / 2
    held = np.array([0.0, -0.3, 0.2, 0.4, -0.1, 0.0, 0.25, -0.4])  # N at midspan, one per period
    t = PERIOD * np.arange(held.size + 1)
    zoh = np.zeros((t.size, n))
    zoh[:-1, mid] = held

    def chained(step, forces):
        x, w = np.zeros(2 * n), [0.0]
        for k, f in enumerate(forces):
            x = step(x, f, k * PERIOD)
            w.append(x[mid])
        return np.array(w)

    # held inputs: against cvodes (BDF) on the dense ode, the same zero-order hold; measured 6e-5
    # relative (generalized-alpha is second order, steps of T1 / 1600)
    w = chained(plant_step(plant, PERIOD), zoh[:-1])
    cvodes = simulate(plant, t=t, y0=(np.zeros(n), np.zeros(n)), u=zoh, method="cvodes", rtol=1e-10,
                      atol=1e-14).q[:, mid]
    assert np.abs(cvodes).max() > 5e-5
    np.testing.assert_allclose(w, cvodes, atol=5e-4 * np.abs(cvodes).max())
    # the disturbance: the loop's steps and the uncontrolled reference (one run) against cvodes
    # with the multi-sine as a function of time
    w = chained(plant_step(plant, PERIOD, push), np.zeros((held.size, n)))
    cvodes = simulate(plant, t=t, y0=(np.zeros(n), np.zeros(n)), u=lambda tk: push.force(tk, n),
                      method="cvodes", rtol=1e-10, atol=1e-14).q[:, mid]
    for response in (w, free_response(plant, t, np.zeros(n), push)[:, mid]):
        np.testing.assert_allclose(response, cvodes, atol=5e-4 * np.abs(cvodes).max())


def test_beam_vibration_cuts_the_midspan_motion_of_the_fe_plant():
    from llnn_sym.specs import load_model

    sc = get_scenario("beam-vibration")
    assert len(sc.q0) == 1002 and get_system(sc.plant).coordinate_names[sc.rms_dof] == "w168"
    result, summary = run_scenario(load_model("pretrained:beam-335"), "beam-vibration", steps=20)
    assert summary["failed_solves"] == 0, summary["failed_statuses"]
    assert summary["rms_coordinate"] == "w168"
    assert np.abs(result.u).max() <= 0.5
    np.testing.assert_array_equal(np.flatnonzero(np.any(result.force != 0, axis=0)), [sc.rms_dof])
    # measured over 0.2 s (one T1, the response building up from rest): 0.2 x
    assert summary["rms_controlled"] < 0.5 * summary["rms_uncontrolled"], summary
