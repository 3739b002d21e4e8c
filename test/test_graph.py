"""The GTSAM pose graph: priors, edges in the right frame, solvers, robust loop edges."""

import io

import numpy as np
import pytest
from slam_py.core.se2 import compose, relative, wrap_angle
from slam_py.graph import _receive, _send, covariance_in_frame, EDGE_LOOP, EDGE_SEQUENTIAL, \
    PoseGraph

STEP = np.array([1.0, 0.0, np.pi / 2])  # four of these close a unit square
COV = np.diag([1e-4, 1e-4, 1e-5])


def square_graph(solver, robust=None, bad_loop=False, drift=0.02, in_process=True):
    """Four sides of a square with drifting odometry, then a loop edge back to the start."""
    graph = PoseGraph(robust, solver, in_process=in_process)
    truth = [np.zeros(3)]
    for _ in range(4):
        truth.append(compose(truth[-1], STEP))
    guess = [np.zeros(3)]
    for _ in range(4):
        guess.append(compose(guess[-1], STEP + np.array([drift, 0.0, drift])))
    for i, pose in enumerate(guess):
        graph.add_node(i, pose)
        if i:
            graph.add_edge(i - 1, i, guess[i - 1], compose(guess[i - 1], STEP), COV,
                           EDGE_SEQUENTIAL)
    target = np.array([0.5, 0.5, 0.0]) if bad_loop else np.zeros(3)
    graph.add_edge(0, 4, np.zeros(3), target, COV, EDGE_LOOP)
    return graph, np.array(truth)


@pytest.mark.parametrize('solver', ['isam2', 'batch'])
def test_loop_edge_pulls_the_square_closed(solver):
    """Solving puts the drifted square back onto the truth, node 0 held by its prior."""
    graph, truth = square_graph(solver)
    poses = graph.optimize()
    np.testing.assert_allclose(poses[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(poses[:, :2], truth[:, :2], atol=2e-3)


def test_solvers_agree():
    """iSAM2 and the batch solve reach the same poses."""
    a = square_graph('isam2')[0].optimize()
    b = square_graph('batch')[0].optimize()
    np.testing.assert_allclose(a[:, :2], b[:, :2], atol=1e-4)
    np.testing.assert_allclose(wrap_angle(a[:, 2] - b[:, 2]), 0.0, atol=1e-4)


def test_robust_kernel_limits_a_wrong_loop():
    """A wrong loop edge bends the square less under a Cauchy kernel than without one."""
    plain = square_graph('batch', None, bad_loop=True)
    robust = square_graph('batch', 'cauchy', bad_loop=True)
    error = [np.abs(g.optimize()[:, :2] - t[:, :2]).max() for g, t in (plain, robust)]
    assert error[1] < 0.5 * error[0]


def test_edges_are_expressed_in_the_first_pose_frame():
    """The measurement and covariance of an edge are rotated into node a's frame."""
    graph = PoseGraph()
    graph.add_node(0, np.array([1.0, 1.0, np.pi / 2]))
    graph.add_node(1, np.array([1.0, 2.0, np.pi / 2]))
    cov = np.diag([4e-4, 1e-4, 1e-5])  # loose along map x
    edge = graph.add_edge(0, 1, np.array([1.0, 1.0, np.pi / 2]), np.array([1.0, 2.0, np.pi / 2]),
                          cov, EDGE_SEQUENTIAL)
    np.testing.assert_allclose(edge.measurement, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(edge.covariance, np.diag([1e-4, 4e-4, 1e-5]), atol=1e-12)
    np.testing.assert_allclose(covariance_in_frame(cov, 0.0), cov)


def test_edge_measurement_is_the_relative_pose():
    """An edge measures se2.relative(pose_a, pose_b), the package's one relative pose."""
    rng = np.random.default_rng(4)
    poses = [np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, np.pi])]  # a half turn apart
    poses += [np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)]) for _ in range(8)]
    graph = PoseGraph()
    for i, pose in enumerate(poses):
        graph.add_node(i, pose)
    for i in range(1, len(poses)):
        edge = graph.add_edge(i - 1, i, poses[i - 1], poses[i], COV, EDGE_SEQUENTIAL)
        np.testing.assert_array_equal(edge.measurement, relative(poses[i - 1], poses[i]))


def test_nodes_must_come_in_order():
    """Adding node 2 before node 1 is refused."""
    graph = PoseGraph()
    graph.add_node(0, np.zeros(3))
    with pytest.raises(ValueError, match='expected 1'):
        graph.add_node(2, np.zeros(3))


def test_loop_residuals_follow_the_loop_edges_as_they_are_added_and_removed():
    """The kept loop list and its arrays agree with the edges searched and residuals()."""
    graph = PoseGraph()
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1], [2.0, 0.5, 0.2], [2.5, 1.0, -0.3]])
    for i, pose in enumerate(poses):
        graph.add_node(i, pose)
    cov = np.eye(3) * 1e-3
    graph.add_edge(0, 1, poses[0], poses[1], cov, EDGE_SEQUENTIAL)
    first = graph.add_edge(0, 2, poses[0], poses[2] + [0.1, 0.0, 0.0], cov, EDGE_LOOP)
    graph.add_edge(1, 2, poses[1], poses[2], cov, EDGE_SEQUENTIAL)
    graph.add_edge(1, 3, poses[1], poses[3] + [0.0, -0.2, 0.05], cov, EDGE_LOOP)
    graph.add_edge(2, 3, poses[2], poses[3], cov, EDGE_SEQUENTIAL)
    for removed in (None, first):
        if removed is not None:
            graph.remove_edge(removed)
        searched = [e for e in graph.edges if e.kind == EDGE_LOOP]
        assert graph.loop_edges() == searched and len(searched) == (1 if removed else 2)
        np.testing.assert_array_equal(graph.loop_residuals(poses),
                                      PoseGraph.residuals(searched, poses))
        assert graph.loop_residuals(poses)[:, 0].min() > 0.09


def ring_graph(n=40, bias=0.01):
    """Make a ring of n nodes on odometry with a heading bias, closed by a loop edge."""
    graph = PoseGraph()
    step = np.array([2 * np.pi * 5.0 / n, 0.0, 2 * np.pi / n])  # a circle of radius 5 m
    guess, truth = [np.zeros(3)], [np.zeros(3)]
    for _ in range(n - 1):
        guess.append(compose(guess[-1], step + np.array([0.0, 0.0, bias])))
        truth.append(compose(truth[-1], step))
    for i, pose in enumerate(guess):
        graph.add_node(i, pose)
        if i:
            graph.add_edge(i - 1, i, guess[i - 1], compose(guess[i - 1], step), COV,
                           EDGE_SEQUENTIAL)
    graph.add_edge(0, n - 1, np.zeros(3), truth[-1], COV, EDGE_LOOP)
    return graph


def confirm(graph, poses, a, b, offset):
    """Add a loop edge a -> b that the current poses meet but for an offset (m along x)."""
    seen = compose(poses[b], np.array([offset, 0.0, 0.0]))
    graph.add_edge(a, b, poses[a], seen, COV, EDGE_LOOP)


@pytest.mark.parametrize('offset', [0.005, 0.3])
def test_adaptive_loop_solve_reaches_the_full_solve(monkeypatch, offset):
    """
    The adaptive loop solve lands where the full one does (every loop relinearised).

    The full solve: SMALL_LOOP_RESIDUAL zero. A large first loop (the ring's drift), then
    a confirming loop a few millimetres off the estimate (one plain update) or decimetres
    off it (relinearised until an update relinearises nothing).
    """
    import slam_py.graph as module
    adaptive, full = ring_graph(), ring_graph()
    first = [adaptive.optimize()]
    with monkeypatch.context() as patch:
        patch.setattr(module, 'SMALL_LOOP_RESIDUAL', (0.0, 0.0))
        first.append(full.optimize())
    assert adaptive.solve_stats == {'small': 0, 'iterated': 1,
                                    'iterations': adaptive.solve_stats['iterations']}
    assert adaptive.solve_stats['iterations'] >= 2  # the drift needs relinearising
    np.testing.assert_allclose(first[0], first[1], atol=1e-9)
    confirm(adaptive, first[0], 5, 30, offset)
    confirm(full, first[1], 5, 30, offset)
    second = adaptive.optimize()
    with monkeypatch.context() as patch:
        patch.setattr(module, 'SMALL_LOOP_RESIDUAL', (0.0, 0.0))
        want = full.optimize()
    assert adaptive.solve_stats['small'] == (1 if offset < module.SMALL_LOOP_RESIDUAL[0] else 0)
    assert np.abs(second - first[0]).max() > 0.1 * offset  # the loop moved the ring
    np.testing.assert_allclose(second[:, :2], want[:, :2], atol=1e-4)
    np.testing.assert_allclose(wrap_angle(second[:, 2] - want[:, 2]), 0.0, atol=1e-4)


def test_a_between_factor_is_linear_in_translation_moves():
    """
    Why RELINEARIZE_THRESHOLD lets translations move ten times further than headings.

    gtsam's Pose2 retraction moves a translation by R v, and a between factor's error is
    affine in translation increments at fixed headings: its linear model is exact for them
    (to rounding), and off by millimetres once a heading turns by 0.01 rad.
    """
    import gtsam
    rng = np.random.default_rng(3)
    a, b = gtsam.Pose2(1.0, 2.0, 0.7), gtsam.Pose2(4.0, -1.0, 2.1)
    factor = gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(3.0, -3.5, 1.3),
                                      gtsam.noiseModel.Unit.Create(3))
    values = gtsam.Values()
    values.insert(0, a)
    values.insert(1, b)
    jacobian, _ = factor.linearize(values).jacobian()
    at = factor.unwhitenedError(values)
    move = np.array([0.3, -0.2, 0.0])
    np.testing.assert_allclose(a.retract(move).translation(),
                               a.translation() + a.rotation().matrix() @ move[:2], atol=1e-12)
    worst = {}
    for turn in (0.0, 0.01):
        errors = []
        for _ in range(20):
            da = np.r_[0.1 * rng.normal(size=2), turn]
            db = np.r_[0.1 * rng.normal(size=2), 0.0]
            moved = gtsam.Values()
            moved.insert(0, a.retract(da))
            moved.insert(1, b.retract(db))
            errors.append(np.abs(factor.unwhitenedError(moved) - at
                                 - jacobian @ np.r_[da, db]).max())
        worst[turn] = max(errors)
    assert worst[0.0] < 1e-9
    assert 1e-4 < worst[0.01] < 1e-2


THRESHOLD_CASES = [((0.05, 0.0, 0.0), False), ((0.15, 0.0, 0.0), True),
                   ((0.0, 0.05, 0.0), False), ((0.0, 0.15, 0.0), True),
                   ((0.0, 0.0, 0.005), False), ((0.0, 0.0, 0.02), True)]


@pytest.mark.parametrize('offset, relinearised', THRESHOLD_CASES)
def test_isam2_relinearises_past_0_1_m_or_0_01_rad(offset, relinearised):
    """iSAM2 (graph._new_isam) relinearises a pose past 0.1 m in x or y or 0.01 rad of heading."""
    import gtsam
    from slam_py.graph import _new_isam
    isam = _new_isam()
    graph = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.001]))
    graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), noise))
    graph.add(gtsam.BetweenFactorPose2(0, 1, gtsam.Pose2(1.0, 0.0, 0.0), noise))
    guess = gtsam.Values()
    guess.insert(0, gtsam.Pose2())
    guess.insert(1, gtsam.Pose2(1.0, 0.0, 0.0).compose(gtsam.Pose2(*offset)))
    isam.update(graph, guess)  # the delta now takes node 1 back by the offset
    result = isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None,
                         True)
    assert (result.getVariablesRelinearized() > 0) == relinearised


def test_a_loop_that_moves_the_graph_without_turning_it_needs_no_relinearising():
    """
    A loop 5 cm off on a ring with no heading drift converges in the solve's fold alone.

    The fold moves the nodes by up to 1.6 cm and turns none past 0.003 rad: below
    RELINEARIZE_THRESHOLD, so the update after it relinearises nothing (with 0.01 m for the
    translation it relinearised most of the ring), and the solve lands on the batch one.
    """
    graph, batch = ring_graph(bias=0.0), ring_graph(bias=0.0)
    batch.solver = 'batch'
    poses, want = graph.optimize(), batch.optimize()
    confirm(graph, poses, 5, 30, 0.05)
    confirm(batch, want, 5, 30, 0.05)
    before = dict(graph.solve_stats)
    solved, want = graph.optimize(), batch.optimize()
    assert graph.solve_stats['iterated'] == before['iterated'] + 1  # a large loop
    assert graph.solve_stats['iterations'] == before['iterations'] + 1  # converged at once
    assert np.abs(solved - poses)[:, :2].max() > 0.01  # the loop moved the ring
    np.testing.assert_allclose(solved[:, :2], want[:, :2], atol=1e-4)
    np.testing.assert_allclose(wrap_angle(solved[:, 2] - want[:, 2]), 0.0, atol=1e-5)


def test_a_small_solve_left_unread_is_read_later_as_it_was():
    """
    optimize(read_small=False) folds a small loop and returns None; estimate() reads it.

    What it reads is what the solve would have returned; a large loop is always read.
    """
    lazy, eager = ring_graph(), ring_graph()
    first = lazy.optimize()
    np.testing.assert_array_equal(eager.optimize(), first)
    for graph in (lazy, eager):
        confirm(graph, first, 5, 30, 0.005)  # a few millimetres: small
    assert lazy.optimize(read_small=False) is None
    assert lazy._pending_graph.size() == 0 and lazy.solve_stats['small'] == 1  # folded
    want = eager.optimize()
    assert np.abs(want - first).max() > 1e-4  # the loop moved the ring a little
    np.testing.assert_allclose(lazy.estimate(), want, atol=1e-9)
    confirm(lazy, want, 5, 30, 0.3)  # decimetres: large, read whatever read_small says
    moved = lazy.optimize(read_small=False)
    assert moved is not None and np.abs(moved - want).max() > 0.03


def test_the_estimate_read_as_numbers_is_isam2s_own():
    """
    The estimate read as numbers equals calculateEstimate after every kind of update.

    LocalIsam keeps the linearisation point as an array and retracts it by the delta;
    checked after new nodes, plain and relinearising updates, loop edges that move the
    whole walk, a factor removed, and headings past pi.
    """
    import gtsam
    from slam_py.graph import _between, _Fold, _pose, _values_array, LocalIsam

    rng = np.random.default_rng(3)
    isam = LocalIsam()
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(0, _pose(np.zeros(3)),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-3))))
    values = gtsam.Values()
    values.insert(0, _pose(np.zeros(3)))
    isam.isam.update(graph, values)
    truth, guess, loop_slots, checked = [np.zeros(3)], [np.zeros(3)], [], 0
    for i in range(1, 160):
        step = np.array([0.5, 0.0, 0.35 if (i // 20) % 2 else -0.3])  # turns past pi
        truth.append(compose(truth[-1], step))
        noisy = step + rng.normal(0.0, [0.03, 0.03, 0.02])
        guess.append(compose(guess[-1], noisy))
        graph = gtsam.NonlinearFactorGraph()
        graph.add(_between(i - 1, i, noisy, COV, None))
        if i % 25 == 0:  # a loop edge to the truth's relative pose from far back
            graph.add(_between(i - 20, i, relative(truth[i - 20], truth[i]), COV, None))
        fold = _Fold(graph, {i: guess[-1]}, (), None, None)  # update inserts the new pose
        remove = tuple(loop_slots[:1]) if i == 120 else ()
        slots, _ = isam.update(fold, remove=remove, relinearize=i % 7 == 0)
        if i % 25 == 0:
            loop_slots.append(slots[-1])
        if i % 3 == 0 or i % 25 == 0:
            for _ in range(2 if i % 25 == 0 else 0):
                isam.update(relinearize=True)
            want = _values_array(isam.isam.calculateEstimate())
            got = isam.estimate()
            np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-9)
            np.testing.assert_allclose(wrap_angle(got[:, 2] - want[:, 2]), 0.0, atol=1e-9)
            checked += 1
    assert checked > 50 and np.abs(want[:, 2]).max() > 3.0  # headings near pi were read


def test_a_gtsam_whose_numbers_differ_gets_its_own_estimate(monkeypatch):
    """Where the kept point and delta do not give calculateEstimate, LocalIsam uses it."""
    import slam_py.graph as module

    monkeypatch.setattr(module, '_retract', lambda theta, delta: theta + delta)  # not Expmap
    graph, truth = square_graph('isam2')
    poses = graph.optimize()
    assert graph._isam._as_numbers is False
    np.testing.assert_allclose(poses[:, :2], truth[:, :2], atol=2e-3)
    good, _ = square_graph('isam2')
    monkeypatch.undo()
    np.testing.assert_allclose(good.optimize(), poses, atol=1e-9)
    assert good._isam._as_numbers is True


# -- iSAM2 in a process of its own ---------------------------------------------------------

def test_isam2_in_its_own_process_solves_bit_for_bit_as_here():
    """The child builds the same factors from the same numbers: the same poses, exactly."""
    here, _ = square_graph('isam2', 'huber', bad_loop=True)
    there, _ = square_graph('isam2', 'huber', bad_loop=True, in_process=False)
    try:
        assert there.isam_pid is not None and here.isam_pid is None
        np.testing.assert_array_equal(there.optimize(), here.optimize())
        for graph in (here, there):  # and after the back-end switches the loop edge off
            graph.remove_edge(graph.loop_edges()[0])
        np.testing.assert_array_equal(there.optimize(), here.optimize())
    finally:
        there.close()


def test_a_closed_or_dead_isam2_process_is_a_clear_error():
    """Closing ends the child; a child that died is named, not a hang or a garbled reply."""
    graph, _ = square_graph('isam2', in_process=False)
    child = graph._isam._child
    graph.close()
    assert child.poll() is not None  # it exited when its pipe closed
    with pytest.raises(RuntimeError, match='closed'):
        graph.optimize()
    graph, _ = square_graph('isam2', in_process=False)
    try:
        graph._isam._child.kill()
        graph._isam._child.wait()
        with pytest.raises(RuntimeError, match=r'iSAM2 process \(pid \d+\) is gone'):
            graph.optimize()
    finally:
        graph.close()


def test_the_batch_solver_runs_here():
    """A batch solve reads the whole graph in this process: no child for it."""
    with pytest.raises(ValueError, match='in_process=False'):
        PoseGraph(None, 'batch', in_process=False)


def test_the_isam2_pipe_carries_numbers_only():
    """Arrays round-trip exactly; objects are refused; an out-of-step header is refused."""
    stream = io.BytesIO()
    sent = {'a': np.arange(5, dtype=np.int64), 'b': np.eye(3)[None], 'c': np.array([True])}
    _send(stream, {'op': 'x'}, sent)
    stream.seek(0)
    header, arrays = _receive(stream)
    assert header == {'op': 'x'} and arrays.keys() == sent.keys()
    for name, array in sent.items():
        np.testing.assert_array_equal(arrays[name], array)
        assert arrays[name].dtype == array.dtype
    assert _receive(stream) is None  # the end of the stream
    with pytest.raises(TypeError, match='carries'):
        _send(io.BytesIO(), {}, {'bad': np.array([{'a': 1}], dtype=object)})
    with pytest.raises(ValueError, match='out of step'):
        _receive(io.BytesIO((1 << 40).to_bytes(8, 'little')))
