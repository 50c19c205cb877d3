"""Mis-tracked targets told apart by the learned rig model (core.consistency)."""

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry
from visuomotor_ros.core.consistency import mistracked, mistracked_targets, tracking_residuals
from visuomotor_ros.core.learner import VisuomotorLearner

GATE_PX = 10.0  # the learner's residual_gate_px default


@pytest.fixture(scope='module')
def trained():
    """Return a hybrid and a rig learner after 120 noisy frames of 5 targets, and the scene."""
    rng = np.random.default_rng(40)
    rig = synthetic.SyntheticRig(noise=0.1)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=5)
    learners = {mode: VisuomotorLearner(mode=mode) for mode in ('hybrid', 'rig')}
    noise = np.random.default_rng(41)
    for E in synthetic.explore_poses(rng, E_home, 120):
        frame = rig.observe(E, targets, noise)
        for learner in learners.values():
            learner.observe(frame, E)
    for learner in learners.values():
        assert learner.rig.observable, learner.rig.status()
    return learners, rig, E_home, targets


def views(rig, E_home, targets, count, seed):
    """Return ``count`` (pose, ids, states) at random poses with every target in view."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        E = E_home @ geometry.random_transform(rng, 0.2, 0.06)
        frame = rig.observe(E, targets, rng)
        if len(frame) == len(targets):
            ids = sorted(frame)
            out.append((E, ids, np.array([frame[i] for i in ids])))
    return out


@pytest.mark.parametrize('mode', ['hybrid', 'rig'])
def test_a_jump_or_a_wrong_id_is_flagged_and_good_targets_never_are(trained, mode, capsys):
    learners, rig, E_home, targets = trained
    learner = learners[mode]
    assert learner.config.residual_gate_px == GATE_PX
    rng = np.random.default_rng(42)
    clean, jumps, swaps = [], 0, 0
    tests = views(rig, E_home, targets, 30, 43)
    for E, ids, states in tests:
        residuals = tracking_residuals(learner, ids, states, E)
        clean.append(residuals.max())
        assert not mistracked(residuals, GATE_PX).any()
        bad = int(rng.integers(len(ids)))
        angle = rng.uniform(0.0, 2.0 * np.pi)
        jumped = states.copy()
        jumped[bad] += 20.0 * np.tile([np.cos(angle), np.sin(angle)], 2)
        flags = mistracked(tracking_residuals(learner, ids, jumped, E), GATE_PX)
        jumps += int(flags[bad] and flags.sum() == 1)
        assert np.array_equal(mistracked_targets(learner, ids, jumped, E), flags)
        swapped = states.copy()
        other = (bad + 1) % len(ids)
        swapped[bad] = states[other]  # the tracker gives another target's point
        flags = mistracked(tracking_residuals(learner, ids, swapped, E), GATE_PX)
        swaps += int(flags[bad] and flags.sum() == 1)
    with capsys.disabled():
        print('\n%s: clean residuals max %.3f px (gate %.0f px); 20 px jumps flagged alone '
              '%d of %d; wrong ids %d of %d' % (mode, max(clean), GATE_PX, jumps, len(tests),
                                                swaps, len(tests)))
    assert max(clean) < 1.0  # measured 0.34 px (the model's error plus noise); margin 0.66 px
    assert jumps == len(tests)
    # A swap is flagged unless the two targets happen to image within the gate.
    assert swaps >= 0.9 * len(tests)


def test_a_changed_model_flags_nothing(trained):
    """Every target off (the grasp changed): the model changed, the tracking did not."""
    learners, rig, E_home, targets = trained
    shift = geometry.transform_from(geometry.rotation_from_rotvec([0.0, 0.05, 0.0]),
                                    [0.01, 0.0, 0.0])
    for E, ids, states in views(rig, E_home, targets, 10, 44):
        moved, _ = rig.project(E @ shift, targets[ids])
        residuals = tracking_residuals(learners['hybrid'], ids, moved, E)
        assert np.all(residuals > GATE_PX)
        assert not mistracked(residuals, GATE_PX).any()


def test_nothing_is_judged_without_an_observable_rig_model():
    rig = synthetic.SyntheticRig()
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(np.random.default_rng(45), E_home, rig, n=4)
    states, _ = rig.project(E_home, targets)
    for mode in ('hybrid', 'extended'):
        residuals = tracking_residuals(VisuomotorLearner(mode=mode), [0, 1, 2, 3], states,
                                       E_home)
        assert np.isnan(residuals).all()
        assert not mistracked(residuals, GATE_PX).any()


def test_the_rule():
    assert mistracked([0.1, 0.2, 0.1, 25.0], GATE_PX).tolist() == [False, False, False, True]
    # Within the gate, or not above 3 x the median: never.
    assert not mistracked([0.1, 0.2, 0.1, 9.0], GATE_PX).any()
    assert not mistracked([12.0, 11.0, 13.0, 30.0], GATE_PX).any()
    # Half or more off: the model changed.
    assert not mistracked([0.1, 0.2, 30.0, 40.0], GATE_PX).any()
    assert mistracked([np.nan, 0.1, 0.2, 0.3, 30.0], GATE_PX).tolist() == [False] * 4 + [True]
    with pytest.raises(ValueError, match='gate_px'):
        mistracked([1.0], 0.0)
    with pytest.raises(ValueError, match='states'):
        tracking_residuals(VisuomotorLearner(mode='rig'), [0, 1], np.zeros((3, 4)), np.eye(4))


def test_the_learner_node_rates_a_mistracked_target_with_confidence_0(trained):
    """``parameter_rows`` with the hand pose: the jumped target's confidence is 0, no other."""
    from visuomotor_ros.nodes.learner import parameter_rows
    learners, rig, E_home, targets = trained
    learner = learners['hybrid']
    E, ids, states = views(rig, E_home, targets, 1, 46)[0]
    features = {i: s for i, s in zip(ids, states)}
    features[ids[2]] = states[2] + 20.0
    plain_ids, plain, none = parameter_rows(learner, features)
    got_ids, rows, mistracked = parameter_rows(learner, features, E)
    assert none == [] and mistracked == [ids[2]] and got_ids == plain_ids == ids
    assert rows[2, 4] == 0.0 and plain[2, 4] > 0.0
    keep = np.arange(len(ids)) != 2
    np.testing.assert_array_equal(rows[keep], plain[keep])
    np.testing.assert_array_equal(np.delete(rows[2], 4), np.delete(plain[2], 4))
