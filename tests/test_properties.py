"""Property-based: malformed datasets, configs, rom.json content and force strings thrown at
the loaders and parsers give a result or a UserError -- never another exception, a hang
(deadlines) or a silent NaN."""
import json
import math
import tomllib

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from llnn_sym.errors import UserError  # noqa: E402
from llnn_sym.rom_folder import read_rom_json  # noqa: E402
from training.config import config_from_dict  # noqa: E402
from training.datasets import load_dataset  # noqa: E402
from llnn_sym.inputs import parse_force  # noqa: E402

FAST = settings(max_examples=60, deadline=2000, suppress_health_check=[HealthCheck.function_scoped_fixture])
numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.complex_numbers(max_magnitude=1e3))
values = st.recursive(st.one_of(st.none(), st.booleans(), numbers.filter(lambda v: not isinstance(v, complex)),
                                st.text(max_size=8)),
                      lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                      max_leaves=12)


@st.composite
def arrays(draw):
    shape = draw(st.lists(st.integers(0, 4), min_size=0, max_size=4))
    dtype = draw(st.sampled_from([np.float64, np.float32, np.int64, np.complex128, np.bool_, "U3"]))
    size = int(np.prod(shape)) if shape else 1
    raw = draw(st.lists(numbers, min_size=size, max_size=size))
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            return np.array(raw, dtype=object).astype(dtype).reshape(shape)
    except (TypeError, ValueError, OverflowError):
        return np.zeros(shape, dtype=dtype)


@FAST
@given(st.dictionaries(st.sampled_from(["t", "q", "qdot", "qddot", "f", "forcing_amplitude", "forcing_omega", "meta"]),
                       arrays(), max_size=8))
def test_malformed_datasets_load_or_raise_dataset_errors(tmp_path, content):
    path = tmp_path / "d.npz"
    np.savez(path, **content)
    try:
        ds = load_dataset(path)
    except UserError:
        return
    for a in ds.arrays().values():
        assert a.dtype == np.float64 and np.all(np.isfinite(a))
    assert ds.samples >= 2 and np.all(np.diff(ds.t, axis=1) > 0)


@FAST
@given(st.dictionaries(st.sampled_from(["model", "data", "train", "other"]),
                       st.one_of(values, st.dictionaries(
                           st.sampled_from(["n", "m", "kinetic", "mass_epsilon", "encoder_width", "potential_depth",
                                            "series", "noise", "lr", "threads", "epochs", "scheduler", "x"]),
                           values, max_size=6)), max_size=4))
def test_malformed_configs_build_or_raise_config_errors(doc):
    try:
        cfg = config_from_dict(doc)
    except UserError:
        return
    assert 1 <= cfg.model.m <= cfg.model.n and math.isfinite(cfg.train.lr)
    tomllib.loads(cfg.to_toml())  # a valid config writes valid TOML


@FAST
@given(st.one_of(values, st.fixed_dictionaries(
    {"n": values, "m": values, "alpha": values, "beta": values, "kinetic": values, "files": values},
    optional={"q_shift": values, "q_scale": values})))
def test_malformed_rom_json_is_read_or_a_model_folder_error(tmp_path, meta):
    try:
        (tmp_path / "rom.json").write_text(json.dumps(meta))
    except (ValueError, TypeError):
        return  # not representable as JSON
    try:
        read = read_rom_json(tmp_path)
    except UserError:
        return
    assert 1 <= read["m"] <= read["n"] and math.isfinite(read["alpha"]) and math.isfinite(read["beta"])


TOKENS = ["t", "1", "2.5", "9", "0", "1e308", "pi", "e", "sin", "exp", "log", "sqrt", "where", "t(1)", "'a'", "2j",
          "(", ")", ",", "+", "-", "*", "/", "**", "<", "==", " ", "lambda", "__import__", "[", "]", "."]


@FAST
@given(st.lists(st.sampled_from(TOKENS), max_size=20).map("".join),
       st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=4))
def test_force_strings_parse_or_raise_and_never_give_nan(text, times):
    try:
        force = parse_force(text, 2)
    except UserError:
        return
    for t in times:
        try:
            value = force(t)
        except UserError:
            continue
        assert value.shape == (2,) and np.all(np.isfinite(value))
