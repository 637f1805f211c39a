"""Reference plan: endpoints exact, holds constant, continuity at boundaries, re-planning."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from controller_target.hal import ParameterError
from controller_target.reference import CartesianTarget, ReferencePlan

Q0 = np.array([0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0])
W1 = np.array([0.6, 0.3, -1.2, 0.4, -0.6, 0.5])
W2 = np.array([-0.5, 0.6, -1.9, -0.3, 0.5, -0.4])


def plan(**kw):
    args = dict(q_start_rad=Q0, waypoints=[W1, W2, Q0], move_s=[1.5, 1.0, 2.0], hold_s=0.5,
                start_delay_s=0.2)
    args.update(kw)
    return ReferencePlan(**args)


def test_layout_and_total_time():
    p = plan()
    assert [(s.kind, s.waypoint) for s in p.segments] == [
        ("hold", -1), ("move", 0), ("hold", 0), ("move", 1), ("hold", 1), ("move", 2), ("hold", 2)]
    assert p.total_s == pytest.approx(0.2 + 1.5 + 0.5 + 1.0 + 0.5 + 2.0 + 0.5)
    times = (-1.0, 0.0, 0.1, 0.2, 1.7, 6.19, 99.0)
    assert [p.segment_index(t) for t in times] == [0, 0, 0, 1, 2, 6, 6]
    assert not p.done(6.19) and p.done(6.2)


def test_endpoints_are_exact_and_at_rest():
    p = plan()
    q, qd, qdd = p.sample(0.2 + 1.5)  # end of move 1 = start of its hold
    assert_array_equal(q, W1)
    assert_array_equal(qd, np.zeros(6))
    q, qd, _ = p.sample(p.total_s)
    assert_array_equal(q, Q0)
    assert_array_equal(p.sample(-1.0)[0], Q0)
    seg = p.segments[3]
    assert_array_equal(seg.q[0], W1)
    assert_array_equal(seg.q[-1], W2)


def test_holds_are_constant():
    p = plan()
    for t in np.linspace(1.7, 2.2, 11)[:-1]:
        q, qd, qdd = p.sample(t)
        assert_array_equal(q, W1)
        assert not qd.any() and not qdd.any()


def test_continuity_of_q_and_qd_across_every_boundary():
    p = plan()
    h = 1e-7
    for seg in p.segments[1:]:
        t = seg.t0_s
        (qa, va, _), (qb, vb, _) = p.sample(t - h), p.sample(t + h)
        assert_allclose(qa, qb, atol=1e-6)
        assert_allclose(va, vb, atol=1e-4)


def test_samples_on_the_grid_are_jtraj_and_between_are_close():
    from robot_model.trajectory import jtraj

    p = plan(start_delay_s=0.0)
    tr = jtraj(Q0, W1, np.array([0.0, 0.7305, 1.5]))
    q, qd, qdd = p.sample(0.7305)  # off the 1 ms grid
    assert_allclose(q, tr.q[1], atol=1e-6)
    assert_allclose(qd, tr.qd[1], atol=1e-4)
    q, qd, qdd = p.sample(0.730)  # on the grid
    tr = jtraj(Q0, W1, np.array([0.0, 0.730, 1.5]))
    assert_allclose(q, tr.q[1], atol=1e-12)
    assert_allclose(qdd, tr.qdd[1], atol=1e-9)


def test_moves_are_sampled_a_block_at_a_time_bit_for_bit():
    """Building a plan samples nothing (it is built on the tick thread at every start); the
    first sample of a move fills only the block it needs; on the grid every sample is
    jtraj's, to the bit, whatever the order the plan is asked in."""
    from controller_target.reference import BLOCK_ROWS
    from robot_model.trajectory import jtraj

    p = plan(start_delay_s=0.0)
    moves = [s for s in p.segments if s.kind == "move"]
    assert all(not s.samples._filled.any() for s in moves)
    move = moves[0]
    k = 3 * BLOCK_ROWS + 5
    p.sample(float(move.t_s[k]))
    assert np.flatnonzero(move.samples._filled).tolist() == [3]
    tr = jtraj(Q0, W1, move.t_s)
    for k in np.random.default_rng(3).permutation(len(move.t_s) - 1)[:300]:
        q, qd, qdd = p.sample(float(move.t_s[k]))
        assert (q == tr.q[k]).all() and (qd == tr.qd[k]).all() and (qdd == tr.qdd[k]).all()
    assert (move.q == tr.q).all() and (move.qd == tr.qd).all() and (move.qdd == tr.qdd).all()


def test_the_compiled_block_fill_is_jtraj_on_random_moves_to_the_bit():
    """_quintic_rows (the sampler's kernel) against jtraj itself over whole random moves of
    several lengths and grids, ends included (s == 1 made exact)."""
    from controller_target.reference import _Samples
    from robot_model.trajectory import jtraj

    rng = np.random.default_rng(5)
    for n, dur, h in ((6, 1.5, 1e-3), (6, 0.0731, 1e-3), (3, 4.0, 2.5e-3), (1, 0.2, 1e-4)):
        q0, q1 = rng.normal(0.0, 1.0, n), rng.normal(0.0, 1.0, n)
        t = np.linspace(0.3, 0.3 + dur, int(round(dur / h)) + 1)
        tr = jtraj(q0, q1, t)
        got = _Samples.quintic(q0, q1, t).whole()
        for a, b in ((got.q, tr.q), (got.qd, tr.qd), (got.qdd, tr.qdd)):
            assert (a.view(np.uint64) == b.view(np.uint64)).all()


def test_sample_with_jerk_is_two_samples_to_the_bit():
    """The task loop's one call against what it replaced: sample(t) and
    (sample(t + a)[2] - qdd) / a, at random instants and at every boundary (before the
    start, in holds, across a move's end, past the end of the plan)."""
    p = plan(start_delay_s=0.2)
    a = 0.01
    edges = [s.t0_s for s in p.segments] + [p.total_s]
    ts = list(np.random.default_rng(9).uniform(-0.1, p.total_s + 0.1, 400))
    ts += [e + d for e in edges for d in (-a, -a / 2, -1e-9, 0.0, 1e-9, a / 2)]
    for t in ts:
        q, qd, qdd, jerk = p.sample_with_jerk(float(t), a)
        q0, qd0, qdd0 = p.sample(float(t))
        jerk0 = (p.sample(float(t) + a)[2] - qdd0) / a
        for got, want in ((q, q0), (qd, qd0), (qdd, qdd0), (jerk, jerk0)):
            assert (np.asarray(got).view(np.uint64) == np.asarray(want).view(np.uint64)).all(), t


def test_remaining_from_replans_to_the_waypoints_left():
    p = plan()
    q_now = np.array([0.3, 0.1, -1.4, 0.2, -0.3, 0.2])
    during_move = p.remaining_from(p.segment_index(1.0), q_now)  # moving to W1
    assert len(during_move.waypoints) == 3
    assert_array_equal(during_move.sample(0.0)[0], q_now)
    assert_array_equal(during_move.segments[0].q1_rad, W1)
    during_hold = p.remaining_from(p.segment_index(1.9), W1, start_delay_s=0.1)  # held at W1
    assert [s.kind for s in during_hold.segments][:2] == ["hold", "move"]
    assert_array_equal(during_hold.segments[1].q1_rad, W2)
    assert during_hold.total_s == pytest.approx(0.1 + 1.0 + 0.5 + 2.0 + 0.5)
    done = p.remaining_from(len(p.segments) - 1, Q0)
    assert done.segments == () and done.total_s == 0.0
    assert_array_equal(done.sample(1.0)[0], Q0)


def test_zero_holds_are_left_out():
    p = plan(hold_s=0.0, start_delay_s=0.0)
    assert [s.kind for s in p.segments] == ["move", "move", "move"]


def test_bad_arguments():
    with pytest.raises(ParameterError, match="move_s has 2 values for 3 waypoints"):
        plan(move_s=[1.0, 1.0])
    with pytest.raises(ParameterError, match=r"move_s\[1\] = 0.0: expected a duration > 0 s"):
        plan(move_s=[1.0, 0.0, 1.0])
    with pytest.raises(ParameterError, match=r"waypoints\[1\] must have shape \(6,\), got \(5,\)"):
        plan(waypoints=[W1, W2[:5], Q0])
    with pytest.raises(ParameterError, match="needs the robot model"):
        plan(waypoints=[CartesianTarget(np.eye(4))], move_s=1.0)


def test_cartesian_line_moves_the_tool_straight(puma):
    q0 = puma.pose("qn")  # the nominal table-top pose, well away from singularities
    T0 = puma.fkine(q0)
    T1 = T0.copy()
    T1[:3, 3] += [0.10, -0.05, 0.08]
    p = ReferencePlan(q0, [CartesianTarget(T1)], move_s=1.0, hold_s=0.2, model=puma)
    assert p.segments[0].kind == "line"
    for t in np.linspace(0.0, 1.0, 9):
        T = puma.fkine(p.sample(t)[0])
        s = (T[:3, 3] - T0[:3, 3]) / np.array([0.10, -0.05, 0.08])
        assert_allclose(s, s[0], atol=1e-4)  # on the straight line
    assert_allclose(puma.fkine(p.sample(1.0)[0]), T1, atol=1e-8)
    assert_array_equal(p.sample(1.0)[1], np.zeros(6))
    (qa, va, _), (qb, vb, _) = p.sample(1.0 - 1e-7), p.sample(1.0 + 1e-7)
    assert_allclose(qa, qb, atol=1e-6)
    assert_allclose(va, vb, atol=2e-3)  # numerical derivative at the end of the line


def test_an_infeasible_cartesian_line_is_refused_with_the_ik_report(puma):
    q0 = np.array([0.0, 0.6, -1.8, 0.0, 0.6, 0.0])
    T1 = puma.fkine(q0)
    T1[:3, 3] += [0.10, -0.05, 0.08]  # runs out of reach
    with pytest.raises(ParameterError, match="Cartesian move to waypoint 1 is not feasible .*IK "
                                             "failed"):
        ReferencePlan(q0, [CartesianTarget(T1)], move_s=1.0, hold_s=0.0, model=puma)
