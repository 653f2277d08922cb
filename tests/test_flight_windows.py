"""Tests of helijax.data.flight_windows: windows from on/off events, their intersection, what they cover."""

import numpy as np

from helijax.data import flight_windows as fw


def test_windows_open_at_on_and_close_at_off_ignoring_repeats():
    t = np.array([1.0, 2.0, 3.0, 5.0, 6.0, 8.0])
    on = np.array([True, True, False, False, True, False])  # a second "on" at 2 s changes nothing
    off = np.array([False, False, True, True, False, False])  # nor a second "off" at 5 s
    np.testing.assert_array_equal(fw.windows(t, on, off, end=10.0), [[1.0, 3.0], [6.0, 10.0]])
    np.testing.assert_array_equal(fw.windows(t, on, off, end=10.0, start_on=True, start=0.5), [[0.5, 3.0],
                                                                                               [6.0, 10.0]])
    assert fw.windows(t, np.zeros(6, bool), off, end=10.0).shape == (0, 2)


def test_intersect_total_inside_describe():
    a = np.array([[0.0, 10.0], [20.0, 30.0]])
    b = np.array([[5.0, 25.0], [28.0, 40.0]])
    both = fw.intersect(a, b)
    np.testing.assert_array_equal(both, [[5.0, 10.0], [20.0, 25.0], [28.0, 30.0]])
    assert fw.total(both) == 12.0 and fw.total(np.zeros((0, 2))) == 0.0
    np.testing.assert_array_equal(fw.inside([4.9, 5.0, 10.0, 15.0, 29.0], both), [False, True, True, False, True])
    assert fw.describe(both) == "5.0, 5.0, 2.0 s" and fw.describe(both, most=1) == "5.0 s and 2 shorter"
