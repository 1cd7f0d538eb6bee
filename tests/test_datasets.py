"""Datasets: RK4 against a tight reference, energy balance, equations of motion, noise, files."""
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import cumulative_simpson, solve_ivp

from llnn_sym import DatasetError, UserError, get_system
from llnn_sym.cli import main as llnn
from training.datasets import RECIPES, Dataset, Recipe, add_noise, generate, load_dataset, smooth

SYSTEMS = ["two-dof", "five-dof"]
#: Seeds of 3-series datasets that stay smooth: for two-dof, a spring passing close to zero
#: length (a kink of V at L = 0) costs RK4 its order; many of the paper's series do pass close.
SMOOTH_SEED = {"two-dof": 22, "five-dof": 3}


def _flat(a):
    """(S, N, k) -> (k, S * N) columns for a mapped CasADi Function."""
    return a.reshape(-1, a.shape[-1]).T


def _mapped(fun, *arrays):
    """A CasADi Function of per-sample vectors, evaluated on every sample of (S, N, k) arrays."""
    S, N = arrays[0].shape[:2]
    return np.asarray(fun.map(S * N)(*map(_flat, arrays))).T.reshape(S, N, -1)


def _reference(ds: Dataset, system) -> np.ndarray:
    """All series of ``ds`` by DOP853 at rtol 1e-11 from rest; states (S, N, 2n) at ds.t."""
    S, n = ds.series, ds.n
    ode = system.ode.map(S)
    A, W = ds.forcing_amplitude, ds.forcing_omega

    def rhs(t, y):
        return np.asarray(ode(y.reshape(S, 2 * n).T, (A * np.sin(W * t)).T)).T.ravel()

    sol = solve_ivp(rhs, (0.0, ds.t[0, -1]), np.zeros(S * 2 * n), method="DOP853",
                    t_eval=ds.t[0], rtol=1e-11, atol=1e-12)
    assert sol.success
    return sol.y.reshape(S, 2 * n, -1).transpose(0, 2, 1)


def _shortest_spring(q):
    """Smallest spring length of the two-dof system (L0x = L0y = 1) over a motion (S, N, 2)."""
    Lx = np.hypot(1 + q[..., 0], q[..., 1])
    Ly = np.hypot(q[..., 0], 1 + q[..., 1])
    return np.minimum(Lx, Ly).min()


@pytest.mark.parametrize("name", SYSTEMS)
def test_rk4_agrees_with_tight_reference_at_fourth_order(name):
    """Max state error of RK4 vs DOP853 (rtol 1e-11) scales as dt^4 (ratio 16 for dt x 2)."""
    system = get_system(name)
    errors = {}
    for dt in (0.01, 0.02):
        ds = generate(name, series=3, dt=dt, seed=SMOOTH_SEED[name], progress=False)
        if name == "two-dof":
            assert _shortest_spring(ds.q) > 0.25
        ref = _reference(ds, system)
        x = np.concatenate([ds.q, ds.qdot], axis=2)
        stride = int(round(0.02 / dt))
        errors[dt] = np.abs(x - ref)[:, ::stride].max()
        assert errors[dt] < 1e-4 * np.abs(ref).max()
    ratio = errors[0.02] / errors[0.01]
    assert 12 < ratio < 20, (errors, ratio)  # 2^4 = 16 for a fourth-order method


@pytest.mark.parametrize("name", SYSTEMS)
def test_energy_balance_of_generated_series(name):
    """E(t) - E(0) = int_0^t (f . qdot - qdot^T C qdot) dt, with Simpson's rule on the samples."""
    system = get_system(name)
    ds = generate(name, series=3, seed=SMOOTH_SEED[name], progress=False)
    E = _mapped(system.energy_function, np.concatenate([ds.q, ds.qdot], axis=2))[..., 0]
    C = _mapped(system.damping_function, ds.q, ds.qdot).reshape(ds.series, ds.samples, ds.n, ds.n)
    power = np.einsum("sni,sni->sn", ds.f, ds.qdot) - np.einsum(
        "sni,snji,snj->sn", ds.qdot, C, ds.qdot
    )
    work = cumulative_simpson(power, x=ds.t, axis=1, initial=0.0)
    residual = np.abs(E - E[:, :1] - work).max()
    scale = np.abs(E).max()
    assert scale > 1e-2
    assert residual < 2e-7 * scale, residual / scale
    # without the damping term the balance must fail clearly: the test can tell
    undamped = cumulative_simpson(np.einsum("sni,sni->sn", ds.f, ds.qdot), x=ds.t, axis=1,
                                  initial=0.0)
    assert np.abs(E - E[:, :1] - undamped).max() > 1e3 * residual


@pytest.mark.parametrize("name, recipe, seed", [("two-dof", "paper", 22), ("five-dof", "noisy", 2),
                                                ("duffing-7", "paper", 2)])
def test_accelerations_are_the_equations_of_motion(name, recipe, seed):
    """force(q, qdot, qddot) of every sample is its applied f, and f = F sin(omega t)."""
    system = get_system(name)
    ds = generate(name, series=3, recipe=recipe, seed=seed, progress=False)
    force = _mapped(system.force_function, ds.q, ds.qdot, ds.qddot)
    np.testing.assert_allclose(force, ds.f, rtol=0, atol=1e-12 * max(1.0, np.abs(ds.f).max()))
    expected_f = ds.forcing_amplitude[:, None] * np.sin(ds.forcing_omega[:, None] * ds.t[..., None])
    np.testing.assert_array_equal(ds.f, expected_f)
    # qddot is also the time derivative of qdot (fourth-order central differences)
    v = ds.qdot
    fd = (v[:, :-4] - 8 * v[:, 1:-3] + 8 * v[:, 3:-1] - v[:, 4:]) / (12 * 0.01)
    assert np.abs(fd - ds.qddot[:, 2:-2]).max() < 1e-5 * np.abs(ds.qddot).max()


@pytest.mark.parametrize("name, recipe, series, forced, amp, omega", [
    ("two-dof", "paper", 50, [1, 2], 5.0, 5.0),
    ("five-dof", "paper", 70, [5], 1.0, 5.0),
    ("five-dof", "noisy", 100, [2, 5], 1.0, 12.0),
    ("duffing-9", "paper", 70, [9], 1.0, 5.0),
])
def test_recipes_match_the_paper(name, recipe, series, forced, amp, omega):
    ds = generate(name, recipe=recipe, duration=0.02, progress=False)
    assert (ds.series, ds.samples) == (series, 3)
    forced0 = [d - 1 for d in forced]
    unforced = [i for i in range(ds.n) if i not in forced0]
    assert np.all(ds.forcing_amplitude[:, unforced] == 0) and np.all(ds.f[..., unforced] == 0)
    assert np.all(np.abs(ds.forcing_amplitude[:, forced0]) <= amp)
    assert np.abs(ds.forcing_amplitude[:, forced0]).max() > 0.8 * amp  # uniform: reaches the bound
    w = ds.forcing_omega[:, forced0]
    assert np.all((0 <= w) & (w <= omega)) and w.max() > 0.8 * omega
    assert np.all(ds.q[:, 0] == 0) and np.all(ds.qdot[:, 0] == 0)  # from rest
    assert ds.meta["recipe_details"]["forced_dofs"] == forced


def test_default_grid_is_1001_samples_over_10_s():
    ds = generate("five-dof", series=2, progress=False)
    assert ds.samples == 1001 and ds.t[0, -1] == pytest.approx(10.0)
    np.testing.assert_allclose(np.diff(ds.t), 0.01, atol=1e-12)
    assert ds.meta["dt"] == 0.01 and ds.meta["duration"] == 10.0


def test_generation_is_reproducible_and_seeded():
    a = generate("two-dof", series=5, seed=7, duration=1.0, progress=False)
    b = generate("two-dof", series=5, seed=7, duration=1.0, progress=False)
    c = generate("two-dof", series=5, seed=8, duration=1.0, progress=False)
    for name in ("q", "qdot", "qddot", "f", "forcing_amplitude", "forcing_omega"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert not np.array_equal(getattr(a, name), getattr(c, name)), name
    assert a.meta == b.meta and a.meta["seed"] == 7


def test_split_is_disjoint_80_20_and_seeded():
    ds = generate("two-dof", series=50, duration=0.05, progress=False)
    train, val = ds.split(0.2, seed=0)
    assert (train.series, val.series) == (40, 10)
    ti, vi = train.meta["split"]["series"], val.meta["split"]["series"]
    assert set(ti).isdisjoint(vi) and sorted(ti + vi) == list(range(50))
    np.testing.assert_array_equal(train.q, ds.q[ti])
    np.testing.assert_array_equal(val.forcing_omega, ds.forcing_omega[vi])
    assert ds.split(0.2, seed=0)[1].meta["split"]["series"] == vi
    assert ds.split(0.2, seed=1)[1].meta["split"]["series"] != vi
    with pytest.raises(UserError, match="at least one series"):
        ds.subset(slice(0, 1)).split()


def test_noise_statistics_match_the_stated_std():
    clean = generate("five-dof", series=30, recipe="noisy", seed=4, progress=False)
    noisy = generate("five-dof", series=30, recipe="noisy", seed=4, noise=0.05, progress=False)
    np.testing.assert_array_equal(noisy.t, clean.t)
    np.testing.assert_array_equal(noisy.forcing_amplitude, clean.forcing_amplitude)
    np.testing.assert_array_equal(noisy.forcing_omega, clean.forcing_omega)
    for name in ("q", "qdot", "qddot", "f"):
        delta = getattr(noisy, name) - getattr(clean, name)
        target = 0.05 * getattr(clean, name).std(axis=(0, 1))
        forced = target > 0
        np.testing.assert_allclose(delta.std(axis=(0, 1))[forced], target[forced], rtol=0.03)
        assert np.all(np.abs(delta.mean(axis=(0, 1)))[forced] < 0.03 * target[forced])
        assert np.all(delta[..., ~forced] == 0)  # unforced DOFs of f stay exact
        np.testing.assert_allclose(noisy.meta["noise_details"]["channel_std"][name],
                                   target / 0.05)
    # noise on consecutive samples is independent (white)
    d = (noisy.q - clean.q)[..., 0].ravel()
    assert abs(np.corrcoef(d[:-1], d[1:])[0, 1]) < 0.03
    assert noisy.meta["noise"] == 0.05 and clean.meta["noise"] == 0.0
    # the noise stream is its own: another noise seed on the same clean data differs
    other = add_noise(clean, 0.05, seed=5)
    assert not np.array_equal(other.q, noisy.q)
    with pytest.raises(UserError, match="already has noise"):
        add_noise(noisy, 0.05, seed=0)


def test_smoothing_cuts_the_noise_and_keeps_the_response():
    clean = generate("five-dof", series=6, recipe="noisy", seed=4, progress=False)
    noisy = add_noise(clean, 0.05, seed=4)
    smoothed = smooth(noisy, 21)
    for name in ("q", "qdot", "qddot"):
        std = getattr(clean, name).std(axis=(0, 1))
        before = (getattr(noisy, name) - getattr(clean, name)).std(axis=(0, 1)) / std
        after = (getattr(smoothed, name) - getattr(clean, name)).std(axis=(0, 1)) / std
        assert np.all(after < before / 2.5), name  # white noise: ~3x smaller in std
        # the clean response (frequencies <= 12 rad/s at 100 samples/s) is nearly untouched
        change = (getattr(smooth(clean, 21), name) - getattr(clean, name)).std(axis=(0, 1)) / std
        assert np.all(change < 5e-3), name
    # a cubic passes exactly
    t = clean.t
    cubic = dataclasses.replace(clean, q=np.repeat((t ** 3 - 2 * t)[..., None], clean.n, axis=2))
    np.testing.assert_allclose(smooth(cubic, 21).q, cubic.q, atol=1e-9)
    assert smoothed.meta["smoothing"] == dict(kind="Savitzky-Golay", window=21, polyorder=3,
                                              arrays=["q", "qdot", "qddot", "f"])
    for bad in (20, 3, 2001):
        with pytest.raises(UserError, match="smoothing window must be an odd integer"):
            smooth(noisy, bad)


def test_a_wide_smoothing_window_changes_the_response_but_keeps_the_equations_of_motion():
    """The filter is linear and time-invariant, so it commutes with the linear part of the EOM."""
    system = get_system("five-dof")
    clean = generate("five-dof", series=3, recipe="noisy", seed=2, progress=False)
    wide = smooth(clean, 81)
    rms = lambda a: np.sqrt(np.mean(a ** 2))  # noqa: E731
    assert rms(wide.qdot - clean.qdot) > 0.03 * rms(clean.qdot)  # 12 rad/s keeps 19 % of its amplitude
    force = _mapped(system.force_function, wide.q, wide.qdot, wide.qddot)
    assert rms(force - wide.f) < 1e-3 * rms(wide.f)  # a response of the same system to the smoothed f
    assert rms(force - clean.f) > 3e-2 * rms(clean.f)  # ... and not to the raw f


# --------------------------------------------------------------------------- files
@pytest.fixture(scope="module")
def small() -> Dataset:
    return generate("five-dof", series=3, duration=0.1, progress=False)


def test_save_load_roundtrip(small, tmp_path):
    path = tmp_path / "sub" / "data.npz"
    small.save(path)
    assert [p.name for p in path.parent.iterdir()] == ["data.npz"]  # no temporary left behind
    back = load_dataset(path, n=5)
    for name, value in small.arrays().items():
        np.testing.assert_array_equal(getattr(back, name), value)
    assert back.meta == small.meta and back.meta["system"] == "five-dof"
    assert json.loads(str(np.load(path)["meta"][()]))["package_version"]
    with pytest.raises(DatasetError, match=r"cannot write dataset file .*sub"):
        small.save(path.parent)  # a directory is in the way
    assert [p.name for p in path.parent.iterdir()] == ["data.npz"]


def test_user_data_without_forcing_and_meta_loads(small, tmp_path):
    path = tmp_path / "user.npz"
    arrays = small.arrays()
    np.savez(path, **{k: arrays[k] for k in ("t", "q", "qdot", "qddot", "f")})
    ds = load_dataset(path)
    assert ds.meta == {} and ds.forcing_amplitude.shape == (3, 5)
    assert not ds.forcing_amplitude.any() and not ds.forcing_omega.any()


def _bad(small, tmp_path, **change):
    arrays = {**small.arrays(), "meta": np.array(json.dumps(small.meta))}
    for k, v in change.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


def _nan_at(a, index):
    a = a.copy()
    a[index] = np.nan
    return a


@pytest.mark.parametrize("change, message", [
    (dict(qddot=None), r"bad\.npz: missing array\(s\) qddot"),
    (dict(t=None, f=None), r"missing array\(s\) t, f"),
    (dict(qdot=np.zeros((3, 11, 4))),
     r"bad\.npz: array qdot has shape \(3, 11, 4\), expected \(3, 11, 5\)"),
    (dict(t=np.zeros(11)), r"array t has shape \(11,\), expected \(S, N\)"),
    (dict(forcing_omega=np.zeros((2, 5))),
     r"array forcing_omega has shape \(2, 5\), expected \(3, 5\)"),
    (dict(q=np.zeros((3, 11))),
     r"array q has shape \(3, 11\), expected \(S, N, n\) = \(3, 11, n\)"),
])
def test_shape_errors_name_file_and_array(small, tmp_path, change, message):
    with pytest.raises(DatasetError, match=message):
        load_dataset(_bad(small, tmp_path, **change))


def test_nan_error_names_array_and_series(small, tmp_path):
    path = _bad(small, tmp_path, f=_nan_at(small.f, (2, 7, 4)))
    with pytest.raises(DatasetError, match=r"bad\.npz: array f has a non-finite value \(nan\) at "
                                           r"index \[2, 7, 4\], in series 2 \(1 series affected\)"):
        load_dataset(path)


def test_non_increasing_time_names_series(small, tmp_path):
    t = small.t.copy()
    t[1, 5] = t[1, 4]
    with pytest.raises(DatasetError, match=r"bad\.npz: array t is not strictly increasing in "
                                           r"series 1: t\[1, 5\] = 0\.04 after t\[1, 4\] = 0\.04"):
        load_dataset(_bad(small, tmp_path, t=t))


def test_dof_count_mismatch(small, tmp_path):
    path = _bad(small, tmp_path)
    with pytest.raises(DatasetError, match=r"bad\.npz: the data have n = 5 DOFs .* model expects "
                                           r"n = 4"):
        load_dataset(path, n=4)


def test_missing_file_directory_and_non_npz(tmp_path):
    with pytest.raises(DatasetError, match=r"dataset file .*nope\.npz does not exist"):
        load_dataset(tmp_path / "nope.npz")
    with pytest.raises(DatasetError, match="is a directory"):
        load_dataset(tmp_path)
    text = tmp_path / "notes.npz"
    text.write_text("t,q\n0,1\n")
    with pytest.raises(DatasetError, match=r"notes\.npz is not an \.npz file: it is not a zip archive") as info:
        load_dataset(text)
    assert "pickle" not in str(info.value)  # numpy's guess for anything it does not know
    npy = tmp_path / "array.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(DatasetError, match=r"array\.npy is a \.npy array, not an \.npz archive"):
        load_dataset(npy)


def test_bad_meta_and_non_numeric_arrays(small, tmp_path):
    with pytest.raises(DatasetError, match="array meta is not a JSON string"):
        load_dataset(_bad(small, tmp_path, meta=np.array("{not json")))
    with pytest.raises(DatasetError, match="array q is not numeric"):
        load_dataset(_bad(small, tmp_path, q=np.full((3, 11, 5), "x")))


@pytest.mark.parametrize("kwargs, message", [
    (dict(system="three-dof"), "unknown system 'three-dof'"),
    (dict(recipe="wild"), "unknown recipe 'wild' for five-dof; expected one of paper, noisy"),
    (dict(series=0), "--series must be at least 1"),
    (dict(noise=-0.1), "--noise must be a finite number >= 0"),
    (dict(seed=-1), "--seed must be a non-negative integer"),
    (dict(duration=1.005), "not a whole number of steps"),
])
def test_generate_rejects_bad_arguments(kwargs, message):
    kwargs = {"system": "five-dof", **kwargs}
    with pytest.raises(UserError, match=message):
        generate(kwargs.pop("system"), progress=False, **kwargs)


def test_cli_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "d.npz"
    assert llnn(["data", "five-dof", "--out", str(out), "--series", "3", "--recipe", "noisy",
                 "--noise", "0.05", "--seed", "9"]) == 0
    summary = capsys.readouterr().out.strip()
    assert summary.count("\n") == 0 and "3 series x 1001 samples" in summary and "q in [" in summary
    ds = load_dataset(out, n=5)
    assert ds.meta["recipe"] == "noisy" and ds.meta["seed"] == 9 and ds.meta["noise"] == 0.05
    assert llnn(["data", "duffing-x", "--out", str(out)]) == 2
    assert "unknown system 'duffing-x'" in capsys.readouterr().err


def test_recipes_table_is_documented():
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    for family in RECIPES.values():
        for name, recipe in family.items():
            paper = isinstance(recipe, Recipe)
            assert recipe.source.startswith("section" if paper else "ours")
            assert f"| {name} |" in readme
