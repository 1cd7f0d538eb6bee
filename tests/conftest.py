"""The benchmark scripts are importable by name in tests (``import reach``), as they import each other;
the libraries compiled from ROM folders (``llnn_sym.library_cache``) go to a temporary cache."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(autouse=True, scope="session")
def _library_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("LLNN_CACHE_DIR", str(tmp_path_factory.mktemp("llnn-cache")))
        yield
