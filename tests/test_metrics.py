"""VLN-CE metrics and QUARD tables against hand-computed cases."""

import math

import numpy as np
import pytest

from lerobot_mobilevla import metrics
from lerobot_mobilevla.envs.planning import OccupancyGrid


def euclid_to(goal):
    goal = np.asarray(goal, dtype=float)
    return lambda p: float(np.linalg.norm(np.asarray(p) - goal))


def test_dtw_hand_computed():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    b = np.array([[0.0, 1.0], [2.0, 1.0]])
    # costs: a0-b0 1, a1-b0 sqrt2, a1-b1 sqrt2, a2-b1 1; best alignment (0,0),(1,0)|(1,1),(2,1) = 2 + sqrt2
    assert metrics.dtw_distance(a, b) == pytest.approx(2 + math.sqrt(2))
    assert metrics.dtw_distance(a, a) == 0.0
    assert metrics.ndtw(a, a) == 1.0
    assert metrics.ndtw(a, b) == pytest.approx(math.exp(-(2 + math.sqrt(2)) / (2 * 3.0)))


def test_dtw_matches_brute_force_recurrence():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(7, 2)), rng.normal(size=(5, 2))
    acc = np.full((8, 6), np.inf)
    acc[0, 0] = 0
    for i in range(1, 8):
        for j in range(1, 6):
            acc[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
    assert metrics.dtw_distance(a, b) == pytest.approx(acc[7, 5])


def test_vln_metrics_success_case():
    # straight 10 m path to a goal at (10, 0); the agent stops 2 m short, after walking 8 m
    path = np.array([[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]])
    ref = np.array([[0.0, 0.0], [10.0, 0.0]])
    m = metrics.vln_episode_metrics(path, ref, euclid_to([10, 0]), called_stop=True, dtw_spacing=None)
    assert m["NE"] == pytest.approx(2.0)
    assert m["SR"] == 1.0 and m["OS"] == 1.0
    assert m["SPL"] == pytest.approx(1.0 * 10 / max(10, 8))
    # DTW: (0,0)-(0,0) 0, (4,0)-(0,0) 4 or -(10,0) 6 -> 4, (8,0)-(10,0) 2: total 6
    assert m["nDTW"] == pytest.approx(math.exp(-6 / (2 * 3.0)))
    assert m["SDTW"] == pytest.approx(m["nDTW"])


def test_vln_success_needs_stop_and_strict_radius():
    path = np.array([[0.0, 0.0], [7.0, 0.0]])
    ref = np.array([[0.0, 0.0], [10.0, 0.0]])
    m = metrics.vln_episode_metrics(path, ref, euclid_to([10, 0]), called_stop=False)
    assert m["NE"] == pytest.approx(3.0) and m["SR"] == 0.0 and m["OS"] == 0.0  # 3.0 is not < 3.0
    assert m["SPL"] == 0.0 and m["SDTW"] == 0.0
    passed = metrics.vln_episode_metrics(np.array([[0, 0], [9, 0], [2, 0]]), ref, euclid_to([10, 0]), called_stop=True)
    assert passed["OS"] == 1.0 and passed["SR"] == 0.0  # came within 1 m, stopped 8 m away
    # SPL with a detour: L0 = 10, travelled 9 + 9 + 9 = 27 -> 10/27
    detour = metrics.vln_episode_metrics(np.array([[0, 0], [9, 0], [0, 0], [9, 0]]), ref, euclid_to([10, 0]), True)
    assert detour["SPL"] == pytest.approx(10 / 27)


def test_geodesic_field_goes_around_a_wall():
    occ = np.zeros((30, 30), dtype=bool)
    occ[15, 0:25] = True  # wall at x in [1.5, 1.6), y < 2.5
    grid = OccupancyGrid(occ, (0.0, 0.0), 0.1)
    field = metrics.GeodesicField(grid, (2.55, 0.55))
    d = field((0.55, 0.55))
    # around the wall's end at y = 2.5: up ~2 m, across, down ~2 m -> about 4.5-5 m, more than the 2 m straight line
    assert 4.3 < d < 5.3
    assert field((2.55, 0.55)) == 0.0


def test_resample_path_spacing():
    p = metrics.resample_path(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.25)
    np.testing.assert_allclose(p[:, 0], [0, 0.25, 0.5, 0.75, 1.0])


def test_quard_success_table():
    results = [("go_to", True), ("go_to", False), ("crawl", True), ("distinguish", False)]
    table = metrics.quard_success_table(results)
    assert list(table) == ["Distinguish", "Go to", "Crawl", "Average"]
    assert table["Go to"] == 0.5 and table["Crawl"] == 1.0 and table["Distinguish"] == 0.0
    assert table["Average"] == pytest.approx(0.5)
    text = metrics.format_quard_table(table)
    assert "| Distinguish | Go to | Crawl | Average |" in text and "| 0.00 | 0.50 | 1.00 | 0.50 |" in text
    with pytest.raises(ValueError, match="valid tasks"):
        metrics.quard_success_table([("fly", True)])


def test_bad_paths_raise():
    with pytest.raises(ValueError):
        metrics.dtw_distance(np.zeros((0, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError):
        metrics.vln_episode_metrics(np.zeros((0, 2)), np.zeros((2, 2)), euclid_to([0, 0]), True)


def test_average_rate_standard_error_matches_hand_values_and_simulated_spread():
    # two tasks: 0.5 of 4 (q = 3 / 6) and 0.25 of 8 (q = 3 / 10) -> sqrt(0.25 / 6 + 0.21 / 10) / 2
    assert metrics.average_rate_standard_error([(0.5, 4), (0.25, 8)]) == pytest.approx(math.sqrt(0.25 / 6 + 0.21 / 10) / 2)
    # a task at 0 of 4 episodes still has a spread: q = 1 / 6
    assert metrics.average_rate_standard_error([(0.0, 4)]) == pytest.approx(math.sqrt((1 / 6) * (5 / 6) / 6))
    # the spread of the QUARD average over repeated evaluations of six tasks at 100 episodes each
    rates = np.array([0.15, 0.40, 0.15, 0.16, 0.20, 0.05])
    simulated = np.random.default_rng(0).binomial(100, rates, size=(20000, 6)).mean(axis=1) / 100
    assert metrics.average_rate_standard_error([(p, 100) for p in rates]) == pytest.approx(simulated.std(), rel=0.03)
    diff, half = metrics.difference_interval(0.216, 0.02, 0.176, 0.015)
    assert diff == pytest.approx(0.04) and half == pytest.approx(1.96 * 0.025)
    with pytest.raises(ValueError, match="episodes > 0"):
        metrics.average_rate_standard_error([(0.5, 0)])
