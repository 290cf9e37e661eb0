import numpy as np
import pytest

from voronav.agent.congestion import CongestionParams, choose, congestion_terms, positions_at, sample_times
from voronav.agent.neighbours import Neighbours

R = 0.3
P = CongestionParams(k_c=1.0, k_g=1.0, k_n=1.0, horizon=4.0, step=0.25)


def _straight(direction, speed=1.0, start=(0.0, 0.0)):
    taus = sample_times(P)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return np.asarray(start) + speed * taus[:, None] * d[None, :]


def _nb(points, velocities=None):
    p = np.asarray(points, float).reshape(-1, 2)
    v = np.zeros_like(p) if velocities is None else np.asarray(velocities, float).reshape(-1, 2)
    return Neighbours.moving(p, v, np.full(len(p), R))


def test_goal_term_is_extra_travel_time_over_the_best():
    cands = np.stack([_straight((1, 0)), _straight((0, 1)), _straight((-1, 0))])
    terms = congestion_terms(cands, np.array([10.0, 12.5, 11.0]), R, Neighbours.empty(), P)
    np.testing.assert_allclose(terms[:, 2], [0.0, 2.5, 1.0])
    np.testing.assert_allclose(terms[:, 1], 0.0)
    np.testing.assert_allclose(terms[:, 3], 0.0)
    np.testing.assert_allclose(terms[:, 0], terms[:, 2])


def test_collision_term_counts_neighbours_in_the_path_and_sooner_costs_more():
    ahead_near = _nb([(1.0, 0.0)])
    ahead_far = _nb([(3.5, 0.0)])
    cands = np.stack([_straight((1, 0)), _straight((0, 1))])
    near = congestion_terms(cands, np.array([10.0, 10.0]), R, ahead_near, P)
    far = congestion_terms(cands, np.array([10.0, 10.0]), R, ahead_far, P)
    assert near[0, 1] > far[0, 1] > 0  # the one in the way soon costs more
    assert near[1, 1] == 0 and far[1, 1] == 0  # going the other way: no conflict
    assert 1.0 <= far[0, 1] <= 2.0 and near[0, 1] <= 2.0
    two = congestion_terms(cands, np.array([10.0, 10.0]), R, _nb([(1.0, 0.0), (2.5, 0.0)]), P)
    assert two[0, 1] > near[0, 1]  # each neighbour in the path adds


def test_collision_term_uses_predicted_motion():
    # a neighbour crossing the candidate's line: collides if it arrives when we do, not if it has passed
    crossing = _nb([(2.0, -2.0)], [(0.0, 1.0)])  # reaches (2, 0) at t = 2, like us
    early = _nb([(2.0, -0.5)], [(0.0, 1.0)])  # has passed (2, 0) long before we get there
    cand = _straight((1, 0))[None]
    assert congestion_terms(cand, np.array([5.0]), R, crossing, P)[0, 1] > 0
    assert congestion_terms(cand, np.array([5.0]), R, early, P)[0, 1] == 0


def test_crowding_term_matches_the_papers_formula():
    # a neighbour 1 m to the side of a robot that stands still: 1 / (max(t, min_time) * d) is largest at t = min_time
    still = np.zeros((1, len(sample_times(P)), 2))
    terms = congestion_terms(still, np.array([3.0]), R, _nb([(0.0, 1.0)]), P)
    assert terms[0, 3] == pytest.approx(1.0 / (P.min_time * 1.0))
    beyond = congestion_terms(still, np.array([3.0]), R, _nb([(0.0, 5 * R + 0.1)]), P)
    assert beyond[0, 3] == 0.0  # outside 5R: no crowding


def test_weights_and_hysteresis():
    cands = np.stack([_straight((1, 0)), _straight((0, 1))])
    nb = _nb([(1.0, 0.0)])
    w = CongestionParams(k_c=3.0, k_g=0.5, k_n=0.0, horizon=4.0, step=0.25)
    t = congestion_terms(cands, np.array([10.0, 11.0]), R, nb, w)
    np.testing.assert_allclose(t[:, 0], 3.0 * t[:, 1] + 0.5 * t[:, 2])
    assert choose(np.array([5.0, 4.8]), 0, 0.3) == 0  # not enough cheaper: keep the current path
    assert choose(np.array([5.0, 4.0]), 0, 0.3) == 1
    assert choose(np.array([5.0, 4.0]), None, 0.3) == 1


def test_positions_at_follows_a_timed_path_and_holds_at_its_end():
    t = np.array([0.0, 1.0, 2.0])
    x = np.array([0.0, 1.0, 1.0])
    y = np.array([0.0, 0.0, 1.0])
    xy = positions_at(np.array([0.0, 0.5, 1.5, 5.0]), t, x, y, t0=0.0)
    np.testing.assert_allclose(xy, [[0, 0], [0.5, 0], [1, 0.5], [1, 1]])


def test_the_terms_distances_are_np_linalg_norms_to_the_bit():
    """The metric's candidate-to-neighbour distances are computed without the (n, k, m, 2) temporary of
    np.linalg.norm(axis=3), and give its values exactly (every replan scores the same)."""
    rng = np.random.default_rng(7)
    params = CongestionParams()
    m = sample_times(params).size
    cands = rng.normal(0, 3, (6, m, 2))
    nb = Neighbours.moving(rng.normal(0, 3, (9, 2)), rng.normal(0, 0.5, (9, 2)), np.full(9, 0.3))
    got = congestion_terms(cands, rng.uniform(10, 20, 6), 0.3, nb, params)
    taus = sample_times(params)
    pred = nb.p[:, None, :] + nb.v[:, None, :] * taus[None, :, None]
    d = np.linalg.norm(cands[:, None, :, :] - pred[None, :, :, :], axis=3)
    crowd = d <= params.crowd_factor * 0.3
    inv = 1.0 / (np.maximum(taus, params.min_time)[None, None, :] * np.maximum(d, 1e-3))
    want_nb = np.where(crowd, inv, 0.0).max(axis=2).sum(axis=1)
    assert crowd.any() and np.array_equal(got[:, 3], want_nb)
