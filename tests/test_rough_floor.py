"""benchmarks/rough_floor.py: the five-dof rough-decay start against the training data's latent range."""
import numpy as np

import rough_floor  # noqa: E402 -- benchmarks/ is on the path (tests/conftest.py)


def test_the_rough_start_leaves_the_training_range_and_half_of_it_meets_the_goal():
    """As recorded in benchmarks/RESULTS.md: from the rough start the 4th latent coordinate goes
    > 10x beyond the training data and DOF 1 misses 1.25 x POD-Galerkin + 0.01; from half of it
    (still 9x beyond) every DOF is within it."""
    full, half = rough_floor.measure((1.0, 0.5))
    assert full["ratio"][3] > 10 and max(full["ratio"][:3]) < 1
    np.testing.assert_allclose(half["ratio"][3], full["ratio"][3] / 2, rtol=0.05)
    misses = np.array(full["llnn"]) > 1.25 * np.array(full["pod_galerkin"]) + 0.01
    assert not full["goal"] and misses.tolist() == [True, False, False, False, False]
    assert half["goal"]
