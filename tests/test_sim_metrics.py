import numpy as np
import pytest

from softnav.sim.metrics import NavigationMetrics, episode_metrics


def straight_line_distance_to(goal):
    return lambda p: float(np.linalg.norm(np.asarray(p) - goal))


def test_direct_path_and_stop_gives_spl_one():
    goal = np.array([2.0, 0.0, 0.0])
    m = NavigationMetrics(straight_line_distance_to(goal), success_distance=0.25)
    m.reset(np.zeros(3))
    for x in (0.5, 1.0, 1.5, 1.9):
        m.update(np.array([x, 0.0, 0.0]))
    m.update(np.array([1.9, 0.0, 0.0]), called_stop=True)
    out = m.compute()
    assert out.success == 1.0
    assert out.path_length == pytest.approx(1.9)
    assert out.spl == pytest.approx(1.0)  # L = 2.0 >= P = 1.9
    assert out.soft_spl == pytest.approx(1 - 0.1 / 2.0)


def test_detour_halves_spl_and_no_stop_means_failure():
    goal = np.array([1.0, 0.0, 0.0])
    m = NavigationMetrics(straight_line_distance_to(goal))
    m.reset(np.zeros(3))
    for p in ([0.0, 0, 0.5], [1.0, 0, 0.5], [1.0, 0, 0.0]):
        m.update(np.array(p))
    no_stop = m.compute()
    assert no_stop.success == 0.0 and no_stop.spl == 0.0
    assert no_stop.soft_spl == pytest.approx(1.0 * 1.0 / 2.0)  # reached (soft success 1), P = 2 L
    m.update(np.array([1.0, 0, 0.0]), called_stop=True)
    assert m.compute().spl == pytest.approx(0.5)


def test_stop_outside_the_radius_fails_and_soft_spl_is_clipped():
    out = episode_metrics(
        distance_to_goal=0.25, start_distance=4.0, path_length=4.0, called_stop=True, success_distance=0.25
    )
    assert out.success == 0.0  # habitat's strict '<'
    far = episode_metrics(
        distance_to_goal=9.0, start_distance=4.0, path_length=1.0, called_stop=True, success_distance=0.25
    )
    assert far.soft_spl == 0.0


def test_unreachable_goal_is_an_error_at_reset():
    m = NavigationMetrics(lambda p: float("inf"))
    with pytest.raises(ValueError, match="unreachable"):
        m.reset(np.zeros(3))
