"""Seeds spread over the first surface: on it, spread as the fully projected choice spreads them."""

import numpy as np
import pytest

from isotrack import Grid, InputError, SampledLevelSet
from isotrack.core import seeding
from isotrack.core._kernels import farthest_points_reference
from isotrack.core.integrate import project_to_surface


def _ellipse(n=120):
    g = Grid((n, n), (-1.0, -1.0), (1.0, 1.0))
    X, Y = g.meshgrid()
    v = np.hypot(X / 0.7, Y / 0.45) - 1.0 + 0.02 * np.sin(5 * X)
    return SampledLevelSet(np.stack([v, v]), np.array([0.0, 1.0]), g), g


def _reference(ls, g, n, seed=0):
    """The choice among candidates projected the whole way (the seeds before CHOICE_STEPS)."""
    near = seeding.near_vertices(ls.grid_values(g, 0.0), g)
    x, _ = project_to_surface(ls, g.points(near), 0.0, iterations=seeding.PROJECTION_STEPS)
    x = x[np.isfinite(x).all(axis=1) & g.contains(x)]
    first = int(np.random.default_rng(seed).integers(len(x)))
    return x[farthest_points_reference(x, n, first)]


def _spacing(x):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    d[np.diag_indices(len(x))] = np.inf
    return d.min()


def test_seeds_are_on_the_surface_and_spread_like_the_fully_projected_choice():
    ls, g = _ellipse()
    x = seeding.surface_points(ls, g, 0.0, 80)
    ref = _reference(ls, g, 80)
    assert x.shape == ref.shape == (80, 2)
    # every seed took all PROJECTION_STEPS: as close to F = 0 as the reference's
    assert np.abs(ls.values(x, 0.0)).max() <= max(1e-12, 2 * np.abs(ls.values(ref, 0.0)).max())
    assert 0.9 < _spacing(x) / _spacing(ref) < 1.1  # spread as well (the choice is chaotic in
    # round-off: candidates 3e-10 apart after three steps pick other ties, not worse ones)


def test_all_steps_before_the_choice_give_the_reference_seeds(monkeypatch):
    ls, g = _ellipse()
    monkeypatch.setattr(seeding, "CHOICE_STEPS", seeding.PROJECTION_STEPS)
    np.testing.assert_array_equal(seeding.surface_points(ls, g, 0.0, 40), _reference(ls, g, 40))


def test_a_candidate_lost_on_the_way_falls_back_to_the_full_projection(monkeypatch):
    ls, g = _ellipse()
    real = seeding.project_to_surface
    calls = []

    def lossy(ls_, x, t, iterations):  # the first (choice) projection loses a candidate
        y, gn = real(ls_, x, t, iterations=iterations)
        calls.append(iterations)
        if len(calls) == 1:
            y[0] = np.nan
        return y, gn

    monkeypatch.setattr(seeding, "project_to_surface", lossy)
    x = seeding.surface_points(ls, g, 0.0, 40)
    assert calls[-1] == seeding.PROJECTION_STEPS  # the fallback ran
    np.testing.assert_array_equal(x, _reference(ls, g, 40))


def test_a_bad_seed_count_is_a_one_line_error():
    ls, g = _ellipse(30)
    with pytest.raises(InputError, match="number of seeds must be positive"):
        seeding.surface_points(ls, g, 0.0, 0)
