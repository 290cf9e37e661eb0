"""Committed runs (variant commit): the promise a robot keeps and what a receiver may conclude from it."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voronav.agent.bvc import buffered_voronoi_cell
from voronav.agent.commit import Commitment, CommitParams, decode_run, encode_run, run_horizon, swept
from voronav.agent.control import ControllerParams, UnicycleLimits, arc_displacement, track

LIM = UnicycleLimits(v_max=1.0, omega_max=2.0, a_max=1.0, alpha_max=4.0, radius=0.3)
DT = 0.1
P = CommitParams()


def test_a_run_round_trips_in_whole_centimetres():
    pts = np.array([[1.234, 2.0], [1.5, 2.25], [2.0, 2.5]])
    run = encode_run(1.0, 2.0, pts, 0.2, 0.01)
    assert run[:2] == [200, 10] and all(isinstance(v, int) for v in run)
    sample, quantum, back = decode_run(1.0, 2.0, run)
    assert sample == pytest.approx(0.2) and quantum == pytest.approx(0.01)
    assert back[0] == pytest.approx([1.0, 2.0])
    assert np.abs(back[1:] - pts).max() <= 0.005 + 1e-12


@pytest.mark.parametrize("run", [[], [200, 10], [200, 10, 1], [0, 10, 1, 2], [200, -1, 1, 2]])
def test_a_run_that_is_not_well_formed_is_none(run):
    assert decode_run(0.0, 0.0, run) is None
    assert swept(0.0, 0.0, run, 0.5, P, 1.0) is None


def test_a_robot_standing_still_is_a_point_and_an_expired_run_grows_by_v_max():
    run = encode_run(3.0, 4.0, np.array([[3.0, 4.0]] * 7), 0.2, 0.01)
    pts, buf = swept(3.0, 4.0, run, 1.0, P, 1.0)
    assert np.allclose(pts, [3.0, 4.0]) and buf == pytest.approx(P.tube + 0.01)
    assert run_horizon(run, P) == pytest.approx(1.4)  # seven points 0.2 s apart
    pts, buf = swept(3.0, 4.0, run, 1.4 + 0.5, P, 1.0)
    assert buf == pytest.approx(P.tube + 0.01 + 0.5)


def test_a_driving_robot_is_the_stretch_of_its_run_up_to_now():
    line = np.array([[0.2 * k, 0.0] for k in range(1, 8)])  # 1 m/s east, a point every 0.2 s
    pts, buf = swept(0.0, 0.0, encode_run(0.0, 0.0, line, 0.2, 0.01), 0.5, P, 1.0)
    assert pts[0] == pytest.approx([0.0, 0.0]) and pts[-1] == pytest.approx([0.5, 0.0])
    assert pts.shape[0] == 4  # 0, 0.2, 0.4 and now
    assert buf == pytest.approx(P.tube + 0.01 + 0.1)  # half the longest gap


def _drive(c: Commitment, pose, v, w, t, wanted, cell=None):
    v, w = c.drive(t, pose, v, w, wanted, cell)
    pts = c.announce(t, pose, v, w, lambda sim: np.array([10.0, 0.0]))
    run = encode_run(float(pose[0]), float(pose[1]), pts, P.sample, P.quantum)
    d = arc_displacement(float(pose[2]), v, w, DT)
    return np.array([pose[0] + d[0], pose[1] + d[1], pose[2] + w * DT]), v, w, run


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=3, max_size=8),
       st.integers(5, 25), st.floats(0.0, 1.0))
def test_a_robot_is_always_where_every_run_it_announced_says_it_can_be(targets, every, brake):
    """Whatever the core wants (targets that jump every few ticks, hard stops), the robot never leaves what any
    of its runs of the last horizon tells a receiver: the stretch up to the receiver's now, with its buffer."""
    assert _strays(targets, every, brake) == []


def test_a_robot_held_back_while_moving_announces_that_it_brakes_not_that_it_stands():
    """A counterexample the search found (random draws, `--hypothesis-profile=explore`): targets behind the robot
    after a few ticks; when no speed kept its runs, the next run announced standing where the robot was while it
    still moved at 0.4 m/s, and it came out 0.090 m from the run of 1.0 s whose buffer is 0.085 m. A run held
    back now brakes as hard as the drive allows, which the robot can drive."""
    assert _strays([(3.0, 1.0), (2.0, 1.0), (0.0, 0.0)], 6, 0.0) == []


def _strays(targets, every, brake) -> list[str]:
    """Every (tick, run) where the robot is outside what a run it sent tells a receiver."""
    out = []
    c = Commitment(P, LIM, DT, ControllerParams(), None)
    pose, v, w = np.array([0.0, 0.0, 0.0]), 0.0, 0.0
    sent: list[tuple[float, float, float, list[int]]] = []
    for k in range(120):
        t = k * DT
        goal = targets[(k // every) % len(targets)]
        wanted = track(pose, v, w, goal, None, LIM, DT)
        if k % 17 == 0 and brake > 0.5:  # now and then the core wants to stop dead
            wanted = (max(0.0, v - LIM.a_max * DT), 0.0)
        new_pose, v, w, run = _drive(c, pose, v, w, t, wanted)
        sent.append((t, float(pose[0]), float(pose[1]), run))
        pose = new_pose
        now = t + DT
        for tb, xb, yb, rb in sent:
            age = now - tb
            if age > P.horizon:
                continue
            pts, buf = swept(xb, yb, rb, age, P, LIM.v_max, DT)
            gap = float(np.min(np.hypot(pts[:, 0] - pose[0], pts[:, 1] - pose[1])))
            if gap > buf + 1e-9:
                out.append(f"t={now:.1f}: {gap:.3f} m from the run sent at {tb:.1f} (buffer {buf:.3f})")
    return out


@settings(max_examples=12, deadline=None)
@given(st.floats(0.0, 1.4), st.floats(-0.8, 0.8), st.floats(2.0, 5.0), st.integers(0, 2))
def test_two_robots_whose_cells_come_from_runs_never_touch(delay, offset, gap, lost):
    """Two robots head-on, each seeing the other only through beacons ``delay`` s old (up to the horizon, every
    ``lost+1``-th one arriving), each moving inside its cell built from the other's run: never closer than the
    two radii."""
    R = 0.3
    lag = int(round(delay / DT))
    robots = [
        dict(pose=np.array([0.0, 0.0, 0.0]), v=0.0, w=0.0, goal=np.array([gap + 2.0, offset]), c=None),
        dict(pose=np.array([gap, offset, math.pi]), v=0.0, w=0.0, goal=np.array([-2.0, 0.0]), c=None),
    ]
    for r in robots:
        r["c"] = Commitment(P, LIM, DT, ControllerParams(), None)
    # before the start each stood still and said so, in a run that bound it up to t = 0 (so each has heard the
    # other from the first tick; past that run's end a receiver grows it by v_max per second of age)
    sent: list[list[tuple[float, float, float, list[int]]]] = [
        [(-lag * DT, float(r["pose"][0]), float(r["pose"][1]),
          encode_run(float(r["pose"][0]), float(r["pose"][1]), np.tile(r["pose"][:2], (max(lag, 1), 1)), P.sample,
                     P.quantum))] for r in robots]
    for k in range(100):
        t = k * DT
        outs = []
        for i, r in enumerate(robots):
            other = sent[1 - i]
            heard = [b for j, b in enumerate(other) if b[0] <= t - lag * DT + 1e-9 and j % (lost + 1) == 0]
            cell = None
            if heard:
                tb, xb, yb, rb = heard[-1]
                pts, buf = swept(xb, yb, rb, t - tb, P, LIM.v_max, DT)
                cell = buffered_voronoi_cell(r["pose"][:2], R, pts, np.full(len(pts), R), np.full(len(pts), buf),
                                             self_id=i, neighbour_ids=np.full(len(pts), 1 - i))
            wanted = track(r["pose"], r["v"], r["w"], r["goal"], cell, LIM, DT)
            outs.append(_drive(r["c"], r["pose"], r["v"], r["w"], t, wanted, cell))
        for i, (r, (new_pose, v, w, run)) in enumerate(zip(robots, outs)):
            sent[i].append((t, float(r["pose"][0]), float(r["pose"][1]), run))
            r["pose"], r["v"], r["w"] = new_pose, v, w
        d = float(np.hypot(*(robots[0]["pose"][:2] - robots[1]["pose"][:2])))
        assert d >= 2 * R - 1e-6, f"t={t:.1f}: {d:.3f} m apart"


def test_the_horizon_is_the_delay_beacons_take_to_arrive():
    """C: the oldest beacon age on arrival over the window, in whole samples, from one sample to ``horizon``; it
    falls back once the old ages leave the window."""
    c = Commitment(P, LIM, DT, ControllerParams(), None)
    assert c.observe(0.0, []) == pytest.approx(P.sample)  # nothing heard: one tick
    assert c.observe(0.1, [0.1, 0.1]) == pytest.approx(0.1)
    assert c.observe(0.2, [0.1, 1.0]) == pytest.approx(1.0)
    assert c.observe(0.3, [1.04]) == pytest.approx(1.1)  # rounded up to whole samples
    assert c.observe(0.4, [7.0]) == pytest.approx(P.horizon)  # at most the horizon
    assert c.observe(0.4 + P.window + 0.05, [0.1]) == pytest.approx(0.1)  # the old ages have left the window


def test_with_no_lag_a_run_binds_only_the_tick_already_chosen():
    """C = one tick: the run is where this tick's command takes the robot; the next tick's command is free (the
    variant then drives as full does)."""
    c = Commitment(P, LIM, DT, ControllerParams(), None)
    c.observe(0.0, [0.1])
    pose = np.array([0.0, 0.0, 0.0])
    v, w = c.drive(0.0, pose, 0.5, 0.0, (0.5, 0.0), None)
    pts = c.announce(0.0, pose, v, w, lambda sim: np.array([5.0, 0.0]))
    assert pts.shape == (1, 2) and pts[0] == pytest.approx([0.05, 0.0])
    run = encode_run(0.0, 0.0, pts, P.sample, P.quantum)
    assert run_horizon(run, P) == pytest.approx(0.1)
    nxt = np.array([0.05, 0.0, 0.0])
    turn = (0.4, 2.0)  # a sharp turn the run did not announce: allowed, nothing binds the next tick
    assert c.drive(0.1, nxt, 0.5, 0.0, turn, None) == pytest.approx(turn)


def test_a_beacon_a_tick_old_is_where_the_ticks_chosen_command_took_the_robot():
    """With the tick given, a beacon one tick old is the run's first point (the command was chosen when it was
    sent), with only the quantum and the arc's sagitta as buffer; without it, the stretch with the tube."""
    from voronav.agent.commit import EXACT

    line = np.array([[0.1 * k, 0.0] for k in range(1, 11)])  # 1 m/s east, a point every 0.1 s
    run = encode_run(0.0, 0.0, line, 0.1, 0.01)
    pts, buf = swept(0.0, 0.0, run, DT, P, 1.0, DT)
    assert pts.shape == (1, 2) and pts[0] == pytest.approx([0.1, 0.0]) and buf == pytest.approx(0.01 + EXACT)
    pts, buf = swept(0.0, 0.0, run, DT, P, 1.0)
    assert pts.shape[0] == 2 and buf == pytest.approx(P.tube + 0.01 + 0.05)
    pts, buf = swept(0.0, 0.0, run, 3 * DT, P, 1.0, DT)  # older: the stretch again (it may have fallen behind)
    assert pts.shape[0] == 4 and buf == pytest.approx(P.tube + 0.01 + 0.05)


@settings(max_examples=400, deadline=None)
@given(n=st.integers(1, 25), scale=st.sampled_from([1e-4, 0.05, 1.0]), seed=st.integers(0, 2**31 - 1),
       upto=st.floats(-0.5, 26.0), repeat=st.booleans())
def test_the_compiled_tube_check_is_numpys_to_the_last_bit(n, scale, seed, upto, repeat):
    """The distance to a run's polyline up to a fractional sample, compiled (agent/_repair.pyx), is numpy's to
    the last bit, zero-length segments and points past either end included: a commitment's tube check, and so
    every run of `commit`, is the same whichever code made it."""
    from voronav.agent import commit as commit_module

    assert commit_module._compiled is not None, "voronav.agent._repair is not built: run `pip install -e .`"
    rng = np.random.default_rng(seed)
    pts = np.cumsum(rng.normal(0.0, scale, (n, 2)), axis=0) + rng.normal(0.0, 10.0, 2)
    if repeat and n > 2:
        pts[1] = pts[0]
    q = pts[int(rng.integers(n))] + rng.normal(0.0, 3 * scale, 2)
    got = commit_module._polyline_distance(q, pts, upto)
    want = commit_module._polyline_distance_numpy(q, pts, upto)
    assert got == want and math.isfinite(got)
