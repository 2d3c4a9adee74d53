"""pih.geometry: arc-length sampling of polylines (hand-worked cases and bad shapes)."""

from __future__ import annotations

import numpy as np
import pytest

from pih.geometry import sample_at_arc_lengths


def test_sampling_interpolates_inside_and_extends_the_last_real_segment_beyond():
    # An L: 3 m east, then 4 m north, then a repeated point (a zero-length last segment).
    pts = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [3.0, 4.0]])
    out, real = sample_at_arc_lengths(pts, np.array([0.0, 1.5, 5.0, 7.0, 9.0]))
    np.testing.assert_allclose(out, [[0, 0], [1.5, 0], [3, 2], [3, 4], [3, 6]])
    assert real.tolist() == [True, True, True, True, False]


def test_a_single_point_is_not_a_path_and_bad_shapes_are_refused():
    out, real = sample_at_arc_lengths(np.array([[2.0, 1.0]]), np.array([0.0, 3.0]))
    np.testing.assert_array_equal(out, [[2.0, 1.0], [2.0, 1.0]])
    assert not real.any()
    for bad in (np.zeros((0, 2)), np.zeros(4), np.zeros((3, 3))):
        with pytest.raises(ValueError, match="needs a \\[P >= 1, 2\\] polyline"):
            sample_at_arc_lengths(bad, np.array([1.0]))
