"""View scores, source selection and depth ranges against hand-computed references."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ibmvs.errors import IbmvsError, InputError
from ibmvs.view_selection import (
    ViewSelectionConfig,
    depth_ranges,
    parse_depth_range,
    select_source_views,
    view_scores,
)


def ring_centers(angles_deg, radius=10.0):
    a = np.radians(np.asarray(angles_deg, np.float64))
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], axis=1)


def brute_force_scores(centers, points, observations, theta0=5.0, sigma1=1.0, sigma2=10.0, rows=None):
    """Plain-Python float64 reference of the MVSNet score (only ``rows`` if given)."""
    n = len(centers)
    seen = [set(int(k) for k in o) for o in observations]
    out = np.zeros((n, n))
    for i in range(n) if rows is None else rows:
        for j in range(n):
            if i == j:
                continue
            total = 0.0
            for p in sorted(seen[i] & seen[j]):
                a = [centers[i][k] - points[p][k] for k in range(3)]
                b = [centers[j][k] - points[p][k] for k in range(3)]
                cos = sum(x * y for x, y in zip(a, b)) / (math.sqrt(sum(x * x for x in a)) * math.sqrt(sum(y * y for y in b)))
                theta = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
                sigma = sigma1 if theta <= theta0 else sigma2
                total += math.exp(-((theta - theta0) ** 2) / (2 * sigma * sigma))
            out[i, j] = total
    return out


def test_scores_match_brute_force_on_ring():
    rng = np.random.default_rng(0)
    centers = ring_centers([0, 3, 8, 20, 45, 90, 180])
    points = rng.uniform(-1, 1, size=(60, 3))
    observations = [np.flatnonzero(rng.random(60) < 0.6) for _ in range(len(centers))]
    observations[6] = np.zeros(0, np.int64)  # a view that sees nothing
    observations[2] = np.concatenate([observations[2], observations[2][:3]])  # duplicates count once
    got = view_scores(centers, points, observations)
    want = brute_force_scores(centers.tolist(), points.tolist(), observations)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)
    assert np.all(got[6] == 0) and np.all(got[:, 6] == 0)
    np.testing.assert_array_equal(np.diag(got), 0)
    np.testing.assert_allclose(got, got.T, rtol=1e-12)
    assert got[0, 1] > 0


def test_scores_custom_config_match_brute_force():
    rng = np.random.default_rng(1)
    centers = rng.normal(size=(5, 3)) * 5
    points = rng.normal(size=(30, 3))
    observations = [np.arange(30)] * 5
    cfg = ViewSelectionConfig(theta0=12.0, sigma1=3.0, sigma2=20.0)
    got = view_scores(centers, points, observations, cfg)
    want = brute_force_scores(centers.tolist(), points.tolist(), observations, 12.0, 3.0, 20.0)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_single_point_gives_analytic_score_and_order():
    # One point at the circle's centre: the angle between views equals their angular separation.
    offsets = [0.0, 90.0, 3.0, 30.0, 5.0, 7.0]
    centers = ring_centers(offsets)
    points = np.zeros((1, 3))
    observations = [np.array([0])] * len(offsets)
    scores = view_scores(centers, points, observations)
    analytic = [
        math.exp(-((d - 5) ** 2) / (2 * (1.0 if d <= 5 else 10.0) ** 2)) for d in offsets[1:]
    ]
    np.testing.assert_allclose(scores[0, 1:], analytic, rtol=1e-9)
    assert scores[0, 4] == pytest.approx(1.0)  # 5 degrees apart: the preferred angle
    # 5° (1.0) > 7° (0.980) > 3° (0.135) > 30° (0.044) > 90° (~0)
    assert select_source_views(scores, 4)[0] == [4, 5, 2, 3]
    assert select_source_views(scores, 10)[0] == [4, 5, 2, 3, 1]


def test_select_source_views_excludes_self_and_zero_and_breaks_ties_by_index():
    scores = np.array(
        [
            [9.0, 2.0, 0.0, 2.0, 1.0],
            [2.0, 9.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0, 0.0, np.nan],
            [1.0, 0.0, 0.0, np.nan, 0.0],
        ]
    )
    assert select_source_views(scores, 2) == [[1, 3], [0], [], [0], [0]]
    assert select_source_views(scores, 4) == [[1, 3, 4], [0], [], [0], [0]]
    with pytest.raises(InputError):
        select_source_views(np.zeros((2, 3)), 1)


def hand_percentile(values, q):
    """Linear interpolation between order statistics (rank q/100 * (n - 1))."""
    v = sorted(values)
    r = q / 100 * (len(v) - 1)
    lo = int(math.floor(r))
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (r - lo) * (v[hi] - v[lo])


def test_depth_range_percentile_formula_and_ignores_points_behind():
    depths = np.arange(1.0, 101.0)  # 1 ... 100
    noisy = np.concatenate([depths, [-5.0, 0.0, -0.1, np.nan, np.inf]])
    out = depth_ranges([depths, noisy])
    want = (0.75 * hand_percentile(depths, 1), 1.25 * hand_percentile(depths, 99))
    assert want == pytest.approx((0.75 * 1.99, 1.25 * 99.01))
    np.testing.assert_allclose(out.ranges, [want, want], rtol=1e-12)
    assert out.origins == ["points", "points"]
    assert out.num_valid == [100, 100]
    assert not out.warnings and not out.errors


def test_depth_range_custom_percentiles_and_margins():
    rng = np.random.default_rng(2)
    depths = rng.uniform(2, 7, size=37)
    cfg = ViewSelectionConfig(percentiles=(5.0, 90.0), margins=(0.9, 1.1))
    out = depth_ranges([depths], config=cfg)
    np.testing.assert_allclose(out.ranges[0], [0.9 * hand_percentile(depths, 5), 1.1 * hand_percentile(depths, 90)])


def test_few_observations_fall_back_to_union_of_source_ranges():
    d0 = np.linspace(2.0, 4.0, 50)
    d1 = np.linspace(3.0, 8.0, 50)
    few = np.array([5.0, 5.5, -1.0])  # 2 valid points
    names = ["a.jpg", "b.jpg", "c.jpg"]
    out = depth_ranges([d0, d1, few], sources=[[1], [0], [1, 0]], names=names)
    r0 = out.ranges[0]
    r1 = out.ranges[1]
    np.testing.assert_allclose(out.ranges[2], [min(r0[0], r1[0]), max(r0[1], r1[1])])
    assert out.origins == ["points", "points", "neighbours"]
    assert len(out.warnings) == 1 and "c.jpg" in out.warnings[0] and "2 observed points" in out.warnings[0]


def test_no_range_available_is_an_error_naming_the_image():
    d0 = np.linspace(2.0, 4.0, 50)
    with pytest.raises(InputError, match="lonely.jpg"):
        depth_ranges([d0, np.array([3.0])], sources=[[], []], names=["a.jpg", "lonely.jpg"])
    # its only source has no point-based range either: still no range
    out = depth_ranges([np.zeros(0), np.array([3.0]), d0], sources=[[1], [0], []], names=["x", "lonely.jpg", "z"], strict=False)
    assert out.origins == ["none", "none", "points"]
    assert len(out.errors) == 2 and "lonely.jpg" in out.errors[1]
    out = depth_ranges([d0, np.zeros(0)], sources=None, names=["a.jpg", "lonely.jpg"], strict=False)
    assert out.origins == ["points", "none"]
    assert np.isnan(out.ranges[1]).all() and "lonely.jpg" in out.errors[0]


def test_depth_min_is_never_non_positive():
    # A cluster of points almost at the camera centre would give d_min ~ 0: clamped with a warning.
    depths = np.concatenate([np.full(20, 1e-12), np.linspace(10.0, 20.0, 80)])
    cfg = ViewSelectionConfig(min_depth_ratio=1e-3)
    out = depth_ranges([depths], config=cfg, names=["near.jpg"])
    d_min, d_max = out.ranges[0]
    assert d_max == pytest.approx(1.25 * hand_percentile(depths, 99))
    assert d_min == pytest.approx(1e-3 * d_max)
    assert "near.jpg" in out.warnings[0] and "clamped" in out.warnings[0]


def test_depth_range_always_positive_and_ordered():
    hypothesis = pytest.importorskip("hypothesis")
    st = pytest.importorskip("hypothesis.strategies")

    @hypothesis.settings(max_examples=60, deadline=None)
    @hypothesis.given(st.lists(st.one_of(st.floats(-1e6, 1e6), st.sampled_from([np.nan, np.inf, -np.inf, 0.0])), min_size=10, max_size=40))
    def check(values):
        d = np.asarray(values)
        out = depth_ranges([d, np.linspace(1, 2, 20)], sources=[[1], [0]], strict=False)
        d_min, d_max = out.ranges[0]
        assert 0 < d_min < d_max < np.inf
        assert out.origins[0] in ("points", "neighbours")

    check()


def test_override_applies_to_every_view():
    out = depth_ranges([np.zeros(0), np.linspace(1, 2, 30)], override=(0.5, 9.0))
    np.testing.assert_array_equal(out.ranges, [[0.5, 9.0], [0.5, 9.0]])
    assert out.origins == ["override", "override"]
    with pytest.raises(InputError):
        depth_ranges([np.zeros(0)], override=(0.0, 9.0))


@pytest.mark.parametrize(
    "text, want",
    [("0.5,10", (0.5, 10.0)), (" 1 , 2.5 ", (1.0, 2.5)), ("1e-3,1e3", (1e-3, 1e3))],
)
def test_parse_depth_range_valid(text, want):
    assert parse_depth_range(text) == want


@pytest.mark.parametrize("text", ["1", "1,2,3", "a,b", "0,1", "-1,2", "2,1", "1,1", "nan,2", "1,inf", "", ","])
def test_parse_depth_range_invalid(text):
    with pytest.raises(InputError, match="--depth-range"):
        parse_depth_range(text)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"theta0": -1.0},
        {"sigma1": 0.0},
        {"sigma2": float("nan")},
        {"num_src": 0},
        {"num_src": 2.5},
        {"percentiles": (99.0, 1.0)},
        {"percentiles": (-1.0, 50.0)},
        {"margins": (1.25, 0.75)},
        {"margins": (0.0, 1.25)},
        {"margins": (1.0, 1.0)},
        {"min_points": 0},
        {"min_depth_ratio": 0.0},
    ],
)
def test_config_validate_rejects(kwargs):
    with pytest.raises(IbmvsError):
        ViewSelectionConfig(**kwargs).validate()


def test_config_defaults_are_valid():
    cfg = ViewSelectionConfig().validate()
    assert (cfg.theta0, cfg.sigma1, cfg.sigma2, cfg.num_src) == (5.0, 1.0, 10.0, 4)
    assert cfg.percentiles == (1.0, 99.0) and cfg.margins == (0.75, 1.25)


def test_geometric_sources_pick_ring_neighbours():
    """Eight cameras on a ring looking at its centre: the sources are the adjacent cameras."""
    from ibmvs.view_selection import geometric_sources

    angles = np.arange(8) * (2 * np.pi / 8)
    centers = np.stack([np.cos(angles), np.sin(angles), np.zeros(8)], 1)
    axes = -centers  # unit optical axes towards the centre
    src = geometric_sources(centers, axes, 2)
    for i, s in enumerate(src):
        assert sorted(s) == sorted([(i - 1) % 8, (i + 1) % 8])
    # views whose axes differ by 60 degrees or more are never sources, however many are asked for
    assert sorted(geometric_sources(centers, axes, 7, max_angle_deg=60.0)[0]) == [1, 7]
