"""The benchmark scripts are importable by name in tests (``import reach``), as they import each other."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
