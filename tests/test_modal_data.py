"""Global-mode recipes (beam modal/points/free, duffing global): shapes, seeding, physics."""
import numpy as np
import pytest

from llnn_sym import get_system
from llnn_sym.systems.beam import beam_of
from training.datasets import RECIPES, generate


def _eom_residual(ds):
    """max |M qddot + C qdot + f_int(q) - f| relative to max |f_int| over all samples."""
    system = get_system(ds.meta["system"])
    S, N, n = ds.q.shape
    flat = [a.reshape(-1, n).T for a in (ds.q, ds.qdot, ds.qddot)]
    force = np.asarray(system.force_function.map(S * N)(*flat)).T
    f_int = np.asarray(system.tangent_function.map(S * N)(flat[0])[0]).T
    return np.abs(force - ds.f.reshape(-1, n)).max() / np.abs(f_int).max()


@pytest.mark.parametrize("system,recipe", [("beam-6", "modal"), ("cantilever-4", "points"),
                                           ("beam-6", "free"), ("five-dof", "global")])
def test_shapes_seeding_and_equations_of_motion(system, recipe):
    ds = generate(system, recipe=recipe, series=2, seed=3, progress=False)
    rec = RECIPES["duffing-N" if system == "five-dof" else "beam-N"][recipe]
    n = get_system(system).m
    assert ds.q.shape == (2, rec.periods * rec.samples_per_period + 1, n)
    T1 = ds.meta["recipe_details"]["first_period"]
    assert ds.meta["dt"] == pytest.approx(T1 / rec.samples_per_period)
    assert _eom_residual(ds) < 1e-8
    short = dict(recipe=recipe, series=2, duration=40 * ds.meta["dt"], progress=False)
    again, other = generate(system, seed=3, **short), generate(system, seed=4, **short)
    for name, a in ds.arrays().items():  # the same seed: bit-identical (first 41 samples)
        assert np.array_equal(a[:, :41] if a.ndim > 1 and a.shape[1] > 41 else a,
                              getattr(again, name)), name
    assert not np.array_equal(ds.q[:, :41], other.q)
    if rec.initial_level[1] == 0:
        assert not ds.q[:, 0].any() and not ds.qdot[:, 0].any()
    if rec.loads == "none":
        assert not ds.f.any()


def test_beam_modal_recipe_reaches_the_nonlinear_regime():
    ds = generate("beam-8", recipe="modal", series=4, seed=0, progress=False)
    w = ds.q[..., beam_of(get_system("beam-8")).dofs("w")]
    peak = np.abs(w).max(axis=(1, 2)) / ds.meta["params"]["thickness"]
    assert peak.max() > 0.8 and peak.min() > 0.1


def test_duffing_global_recipe_moves_the_whole_chain():
    ds = generate("duffing-20", recipe="global", series=4, progress=False)
    rms = ds.q.std(axis=(0, 1))
    assert rms.min() > 0.05 * rms.max()  # the paper recipe leaves far DOFs ~1e-16


def test_unknown_recipe_names_the_valid_ones():
    from llnn_sym.errors import UserError

    with pytest.raises(UserError, match="modal, points, free"):
        generate("beam-4", recipe="paper", progress=False)


def test_a_mixed_recipe_is_its_parts_generated_alone_and_concatenated():
    import dataclasses

    from llnn_sym.errors import UserError

    rec = RECIPES["beam-N"]["modal-8"]
    one = generate("beam-6", recipe="modal", series=2, seed=0, progress=False)
    short = dict(duration=20 * one.meta["dt"], seed=0, progress=False)
    mixed = generate("beam-6", recipe="modal-8", **short)
    assert mixed.series == rec.series == sum(p.series for p in rec.parts)
    RECIPES["beam-N"]["_part"] = dataclasses.replace(rec.parts[1])
    try:
        alone = generate("beam-6", recipe="_part", **short)
    finally:
        del RECIPES["beam-N"]["_part"]
    assert np.array_equal(mixed.q[rec.parts[0].series:], alone.q)
    assert np.array_equal(mixed.f[:2, :21], generate("beam-6", recipe="modal", series=16, **short).f[:2])
    assert [p["modes"] for p in mixed.meta["recipe_details"]["parts"]] == [4, 8]
    with pytest.raises(UserError, match="--series must be 40"):
        generate("beam-6", recipe="modal-8", series=3, **short)
