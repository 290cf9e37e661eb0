import json
import math

import numpy as np
import pytest
from shapely.geometry import box

from voronav.world.geometry import WorldMap
from voronav.world.metrics import COUNTER_KEYS, MetricsRecorder, RunMetrics, classify, validate_run
from voronav.world.sim import Event, Limits, StallDetector, World, WorldState

LIM = Limits(v_max=1.0, omega_max=2.0, a_max=1.0, alpha_max=4.0)
ROOM = WorldMap((0.0, 0.0, 20.0, 20.0), (box(9.0, 9.0, 11.0, 11.0),))


def end_state(arrived, collided, *, odometer=None, arrival_time=None, alive=None, t=100.0, xs=None):
    n = len(arrived)
    arrived = np.array(arrived, bool)
    xs = np.arange(n) * 2.0 + 1.0 if xs is None else np.asarray(xs, float)
    return WorldState(
        ids=np.arange(n), x=xs, y=np.full(n, 2.0), theta=np.zeros(n), v=np.zeros(n), omega=np.zeros(n), t=t,
        radius=np.full(n, 0.3), arrived=arrived, collided=np.array(collided, bool),
        alive=np.ones(n, bool) if alive is None else np.array(alive, bool),
        odometer=np.zeros(n) if odometer is None else np.array(odometer, float),
        arrival_time=(np.where(arrived, 50.0, np.nan) if arrival_time is None else np.array(arrival_time, float)),
        touching_obstacle=np.zeros(n, bool))


# ------------------------------------------------------------------ classification and RunMetrics
def test_classification_on_hand_made_end_states():
    # 0 success; 1 collided and arrived; 2 deadlocked (timed out); 3 collided and stuck -> collided only;
    # 4 stalled -> deadlocked; 5 success
    arrived = [True, True, False, False, False, True]
    collided = [False, True, False, True, False, False]
    stalled = np.array([False, False, False, True, True, False])
    s = end_state(arrived, collided, odometer=[40.0, 38.0, 10.0, 5.0, 7.0, 42.0],
                  arrival_time=[60.0, 70.0, np.nan, np.nan, np.nan, 80.0])
    success, col, dead = classify(s.arrived, s.collided, stalled)
    assert success.tolist() == [True, False, False, False, False, True]
    assert col.tolist() == collided
    assert dead.tolist() == [False, False, True, False, True, False]
    assert np.all(success.astype(int) + col + dead == 1)
    m = MetricsRecorder().finish(s, stalled, {"replans": 7, "messages_dropped": 3}, wall_time=1.5)
    assert (m.agents, m.arrived, m.collided, m.deadlocked, m.stalled) == (6, 3, 2, 2, 1)
    assert m.success_rate == pytest.approx(1 - 2 / 6 - 2 / 6)
    assert m.success_rate == pytest.approx(1 - m.deadlock_rate - m.collision_rate)
    assert m.path_length == pytest.approx(40.0)  # mean over all arrived agents
    assert m.makespan == 80.0 and m.mean_time_to_goal == pytest.approx(70.0)
    assert m.replans == 7 and m.messages_dropped == 3 and m.bookings_granted == 0
    assert m.sim_time == 100.0 and m.wall_time == 1.5
    assert m.min_separation == pytest.approx(2.0 - 0.6)  # never observed: the end state's gap


def test_nothing_arrived_gives_nan_and_json_none():
    s = end_state([False, False], [False, False], alive=[True, False])
    m = MetricsRecorder().finish(s, None, {}, wall_time=0.2)
    assert m.deadlocked == 2 and m.success_rate == 0.0 and m.died == 1
    assert math.isnan(m.path_length) and math.isnan(m.makespan) and math.isnan(m.tick_p50_ms)
    d = m.to_dict()
    assert d["path_length"] is None and d["makespan"] is None and d["tick_p99_ms"] is None
    assert set(d) >= {f for f in RunMetrics.__dataclass_fields__}
    json.dumps(d, allow_nan=False)


def test_unknown_counter_and_tick_times():
    s = end_state([True], [False])
    rec = MetricsRecorder()
    rec.add_tick_times(np.arange(1, 101, dtype=float))
    m = rec.finish(s, None, {"tick_ms": [1000.0]}, wall_time=1.0)
    assert m.tick_p50_ms == pytest.approx(np.percentile(np.r_[np.arange(1, 101), 1000.0], 50))
    assert m.tick_p99_ms > 99.0
    assert math.isnan(m.min_separation)  # one agent
    with pytest.raises(ValueError, match="unknown counters"):
        rec.finish(s, None, {"replan": 1})
    assert "bookings_expired" in COUNTER_KEYS


def test_recorder_with_world_min_separation_and_collisions():
    # Two robots swap places through each other within one step: the recorder's swept gap sees the overlap.
    lim = Limits(v_max=10.0, omega_max=2.0, a_max=1e6, alpha_max=1e6)
    world = World(WorldMap((0.0, 0.0, 20.0, 20.0)), np.array([[19.0, 10.0], [1.0, 10.0]]), lim, 0.1, 0.3)
    s = world.initial_state([0, 1], np.array([[5.0, 10.0, 0.0], [6.0, 10.0, math.pi]]), 0.3)
    rec = MetricsRecorder(keep_trajectory=True)
    rec.observe(s)
    assert rec.min_separation == pytest.approx(0.4)
    s, ev = world.step(s, {0: (10.0, 0.0), 1: (10.0, 0.0)})
    rec.observe(s, ev)
    assert rec.min_separation == pytest.approx(-0.6)
    assert rec.event_counts == {"contact_robot": 1}
    m = rec.finish(s, None, {}, wall_time=0.0)
    assert m.collided == 2 and m.min_separation == pytest.approx(-0.6)
    assert m.robot_contact == 2 and m.obstacle_contact == 0
    assert rec.trajectory().shape == (2, 2, 3)


def test_recorder_counts_event_contacts_even_if_state_disagrees():
    s = end_state([True, True], [False, False])
    rec = MetricsRecorder()
    rec.observe(s, [Event(1.0, "contact_obstacle", 1)])
    m = rec.finish(s, None, {})
    assert m.collided == 1 and m.obstacle_contact == 1 and m.robot_contact == 0


def test_contacts_split_by_what_was_hit():
    # robot 0 hits a wall and later robot 1; robot 1 touches robot 0 twice (counted once); robot 2 never
    s = end_state([True, True, True], [False, False, False])
    rec = MetricsRecorder()
    rec.observe(s, [Event(1.0, "contact_obstacle", 0)])
    rec.observe(s, [Event(2.0, "contact_robot", 0, 1), Event(2.0, "arrival", 2)])
    rec.observe(s, [Event(3.0, "contact_robot", 1, 0)])
    m = rec.finish(s, None, {})
    assert (m.collided, m.robot_contact, m.obstacle_contact) == (2, 2, 1)


# ------------------------------------------------------------------ stall detector on a hand series
def test_stall_detector_window_semantics():
    det = StallDetector(window=30.0, min_progress=0.25)
    stalled = {}
    for k in range(0, 91, 10):
        # robot 0: 0.1 per 10 s (0.3 per window: enough); robot 1: 0.05 per 10 s (0.15 per window: stalled);
        # robot 2: stuck until t = 60, then drives 1 m per 10 s
        p = np.array([10.0 - 0.01 * k, 10.0 - 0.005 * k, 20.0 - max(0, k - 60) * 0.1])
        stalled[k] = det.update(float(k), p).tolist()
    assert stalled[20] == [False, False, False]
    assert stalled[30] == [False, True, True]
    assert stalled[60] == [False, True, True]
    assert stalled[70] == [False, True, False]  # best improved by 1 m since t = 40
    assert stalled[90] == [False, True, False]


# ------------------------------------------------------------------ validate_run
def _valid_trajectory():
    # two robots driving parallel to the x axis at 1 m/s, 2 m apart, dt 0.1
    t = np.arange(50) * 0.1
    traj = np.zeros((50, 2, 3))
    traj[:, 0, 0] = 2.0 + t
    traj[:, 0, 1] = 3.0
    traj[:, 1, 0] = 2.0 + t
    traj[:, 1, 1] = 5.0
    return traj


def test_validate_run_passes_a_valid_trajectory():
    assert validate_run(ROOM, _valid_trajectory(), 0.3, LIM, 0.1) == []


@pytest.mark.parametrize("omega1", [-0.05, -0.4])
def test_validate_run_agrees_with_a_simulated_run(omega1):
    # robot 1 curves right: gently (stays in the room) or tightly (drives out through the left edge)
    world = World(ROOM, np.array([[18.0, 3.0], [18.0, 17.0]]), LIM, 0.1, 0.3)
    s = world.initial_state([0, 1], np.array([[2.0, 3.0, 0.0], [2.0, 17.0, 0.0]]), 0.3)
    rec = MetricsRecorder(keep_trajectory=True)
    rec.observe(s)
    events = []
    for k in range(150):
        s, ev = world.step(s, {0: (1.0, 0.1 * math.sin(0.1 * k)), 1: (1.0, omega1)})
        rec.observe(s, ev)
        events += ev
    msgs = validate_run(ROOM, rec.trajectory(), 0.3, LIM, 0.1, max_messages=1000)
    contacts = [e for e in events if e.kind.startswith("contact")]
    if omega1 == -0.05:
        assert msgs == [] and contacts == []
    else:
        assert contacts and [(e.kind, e.robot) for e in contacts] == [("contact_obstacle", 1)]
        assert msgs and all("robot 1 leaves the map bounds" in m for m in msgs)


def test_validate_run_flags_overlap():
    traj = _valid_trajectory()
    traj[20, 1, 1] = 3.5  # robot 1 jumps next to robot 0 (also an over-speed)
    msgs = validate_run(ROOM, traj, 0.3, LIM, 0.1)
    assert any("robots 0 and 1 overlap" in m and "step 20" in m for m in msgs)


def test_validate_run_flags_obstacle_hit_and_bounds():
    traj = _valid_trajectory()
    traj[:, :, 0] += 5.0  # x from 7 to 11.9
    traj[:, 0, 1] = 8.8  # 0.2 m below the block: the disk (r = 0.3) touches it while x in [8.7, 11.3]
    traj[:, 1, 1] = 19.8  # leaves the top edge
    msgs = validate_run(ROOM, traj, 0.3, LIM, 0.1)
    hits = [m for m in msgs if "robot 0 hits an obstacle" in m]
    assert hits and all("step" in m for m in hits)
    assert any("robot 1 leaves the map bounds" in m for m in msgs)


def test_validate_run_flags_over_speed_turn_rate_and_reverse():
    traj = _valid_trajectory()
    traj[30:, 0, 0] += 0.05  # one step of 1.5 m/s
    traj[40:, 1, 2] += 0.3  # a heading jump of 3 rad/s
    msgs = validate_run(ROOM, traj, 0.3, LIM, 0.1, ids=[7, 8])
    assert any("robot 7 moves at 1.5000 m/s" in m for m in msgs)
    assert any("robot 8 turns at 3.0000 rad/s" in m for m in msgs)
    back = _valid_trajectory()[::-1].copy()  # the same path driven backwards
    assert any("drives backwards" in m for m in validate_run(ROOM, back, 0.3, LIM, 0.1))
    rev = Limits(1.0, 2.0, 1.0, 4.0, v_min=-1.0)
    assert validate_run(ROOM, back, 0.3, rev, 0.1) == []


def test_validate_run_caps_messages():
    traj = np.zeros((30, 2, 3))
    traj[:, :, 0] = 5.0
    traj[:, :, 1] = 5.0  # the two robots coincide at every step
    msgs = validate_run(ROOM, traj, 0.3, LIM, 0.1, max_messages=10)
    assert len(msgs) == 11 and msgs[-1] == "... and 20 more violations"
