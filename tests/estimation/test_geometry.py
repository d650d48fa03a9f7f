import numpy as np
import pytest

from app.estimation.geometry import count_wall_crossings, points_in_polygon, polygon_area_m2

SQUARE = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], dtype=float)
L_SHAPE = np.array([[0, 0], [4, 0], [4, 2], [2, 2], [2, 4], [0, 4]], dtype=float)


def test_points_in_polygon_square_and_concave():
    pts = np.array([[1, 1], [5, 1], [3, 3], [np.nan, 1], [-0.1, 2]])
    assert points_in_polygon(pts, SQUARE).tolist() == [True, False, True, False, False]
    # (3, 3) is in the notch of the L: outside.
    assert points_in_polygon(pts, L_SHAPE).tolist() == [True, False, False, False, False]


def test_points_in_polygon_rejects_bad_polygon():
    with pytest.raises(ValueError, match="Expected polygon_m"):
        points_in_polygon(np.zeros((1, 2)), np.zeros((2, 2)))


def test_count_wall_crossings():
    walls = np.array([[[2, -1], [2, 5]], [[-1, 3], [5, 3]]], dtype=float)
    start = np.array([[1, 1]])
    end = np.array([[3, 1], [1, 2], [3, 4]])
    crossed = count_wall_crossings(start, end, walls)
    assert crossed.shape == (1, 3, 2)
    assert crossed.sum(axis=2).tolist() == [[1, 0, 2]]


def test_polygon_area():
    assert polygon_area_m2(SQUARE) == pytest.approx(16.0)
    assert polygon_area_m2(L_SHAPE) == pytest.approx(12.0)


def test_distance_to_polygon():
    from app.estimation.geometry import distance_to_polygon_m

    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], dtype=float)
    points = np.array([[2, 2], [5, 2], [6, 7], [-1, -1], [4, 2], [np.nan, 1]])
    got = distance_to_polygon_m(points, square)
    np.testing.assert_allclose(got[:5], [0.0, 1.0, np.hypot(2, 3), np.sqrt(2), 0.0], atol=1e-12)
    assert np.isnan(got[5])
    ell = np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4]], dtype=float)  # concave: the notch is outside
    np.testing.assert_allclose(distance_to_polygon_m(np.array([[2.0, 2.0]]), ell), [1.0])
