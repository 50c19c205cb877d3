"""The hybrid learner (rig model under the tiles) against a synthetic rig's exact cameras."""

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, visuomotor
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner


def explore(learner, rig, rng, E_home, targets, frames, noise_rng=None):
    """Feed ``frames`` exploration frames; return the rank-1 updates made."""
    updates = 0
    for E in synthetic.explore_poses(rng, E_home, frames):
        updates += learner.observe(rig.observe(E, targets, noise_rng), E)
    return updates


def random_states(rng, rig, E_home, count):
    """Return ``count`` (E, P_B, state) at random hand poses the exploration did not visit."""
    out = []
    while len(out) < count:
        E = E_home @ geometry.random_transform(rng, 0.25, 0.08)
        P_S = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 0.7)])
        P_B = (E @ np.append(P_S, 1.0))[:3]
        s, depth = rig.project(E, P_B[None])
        if rig.visible(s, depth, margin=40.0)[0]:
            out.append((E, P_B, s[0]))
    return out


def scene_states(rng, rig, E_home, targets, count):
    """Return ``count`` (E, P_B, state) of the scene's targets at random unvisited hand poses."""
    out = []
    while len(out) < count:
        E = E_home @ geometry.random_transform(rng, 0.25, 0.08)
        s, depth = rig.project(E, targets)
        visible = np.flatnonzero(rig.visible(s, depth, margin=40.0))
        if len(visible):
            i = int(rng.choice(visible))
            out.append((E, targets[i], s[i]))
    return out


def test_noise_free_hybrid_gives_the_true_parameters_of_unvisited_states():
    rng = np.random.default_rng(30)
    rig = synthetic.SyntheticRig()
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    learner = VisuomotorLearner(mode='hybrid')
    explore(learner, rig, rng, E_home, targets, 120)
    assert learner.rig.observable, learner.rig.status()
    worst = 0.0
    tests = random_states(np.random.default_rng(31), rig, E_home, 40)
    for E, P_B, state in tests:
        truth = rig.true_parameters(E, P_B)
        got = learner.parameters(state)
        worst = max(worst, np.abs(got - truth).max() / np.abs(truth).max())
        confidence = learner.confidence(state)
        assert np.array_equal(confidence.parameters, got)
        assert confidence.coverage.tolist() == [1.0, 1.0]
    print('\nnoise-free hybrid: worst relative parameter error %.2e over %d unvisited states'
          % (worst, len(tests)))
    assert worst < 1e-6


def prediction_mae(learner, rig, tests, rng):
    """Mean absolute true-motion prediction error (px) at the states of ``tests``."""
    errors = []
    for E, P_B, state in tests:
        E2 = E @ geometry.random_transform(rng, 0.2, 0.06)
        s2, depth = rig.project(E2, P_B[None])
        if not rig.visible(s2, depth)[0]:
            continue
        H = geometry.invert_transform(E2) @ E
        errors.append(np.abs(learner.predict(state, H) - s2[0]))
    return float(np.mean(errors)), len(errors)


@pytest.fixture(scope='module')
def noisy_runs():
    """0.25 px noise, 4 targets, 300 frames: per arm, the unvisited states known and the MAE."""
    results = {}
    for arm in ('hybrid', 'rig', 'extended'):
        rng = np.random.default_rng(32)
        rig = synthetic.SyntheticRig(noise=0.25)
        E_home = synthetic.home_pose()
        targets = synthetic.scene_targets(rng, E_home, rig, n=4)
        learner = VisuomotorLearner(mode=arm)
        explore(learner, rig, rng, E_home, targets, 300, np.random.default_rng(33))
        tests = random_states(np.random.default_rng(34), rig, E_home, 100)
        ok = [t for t in tests if np.isfinite(learner.parameters(t[2])).all()]
        results[arm] = (prediction_mae(learner, rig, ok, np.random.default_rng(35))
                        if ok else (np.inf, 0), len(ok))
    return results


@pytest.mark.parametrize('mode', ['hybrid', 'rig'])
def test_noisy_rig_modes_predict_unvisited_states_far_better_than_tiles(
        mode, noisy_runs, capsys):
    """Prediction at 100 random states the exploration never visited."""
    with capsys.disabled():
        for arm in (mode, 'extended'):
            (mae, n), known = noisy_runs[arm]
            print('\n%s: %d of 100 unvisited states have parameters; true-motion MAE %.4f px '
                  '(%d motions)' % (arm, known, mae, n))
    (mae, n), known = noisy_runs[mode]
    assert known == 100 and n >= 80
    # Measured 0.0195 (rig) and 0.0257 px (hybrid); margin 0.03 px. The tiles alone know
    # fewer of these states and predict them far worse.
    assert mae < 0.056
    (tiles_mae, _), tiles_known = noisy_runs['extended']
    assert tiles_known < 100 or tiles_mae > 5 * mae


def test_grasp_change_is_detected_and_relearned():
    rng = np.random.default_rng(36)
    rig = synthetic.SyntheticRig(noise=0.1)
    noise = np.random.default_rng(37)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    learner = VisuomotorLearner(mode='hybrid')
    explore(learner, rig, rng, E_home, targets, 150, noise)
    assert learner.rig.observable and learner.stats.change_alarms == 0
    weight = learner.field.weight.sum()
    change = geometry.transform_from(geometry.rotation_from_rotvec(
        np.radians([3.0, 3.0, 0.0])), [0.01, 0.0, 0.0])
    rig.mounts = [change @ m for m in rig.mounts]
    frames = 0
    for E in synthetic.explore_poses(rng, E_home, 60):
        learner.observe(rig.observe(E, targets, noise), E)
        frames += 1
        if learner.stats.change_alarms:
            break
    assert learner.stats.change_alarms == 1, 'the grasp change was not detected'
    assert learner.field.weight.sum() <= 0.1 * weight + 1e-9, 'the residual field was kept'
    print('\ngrasp change detected after %d frames' % frames)
    explore(learner, rig, rng, E_home, targets, 40, noise)
    tests = random_states(np.random.default_rng(38), rig, E_home, 40)
    mae, n = prediction_mae(learner, rig, tests, np.random.default_rng(39))
    print('after 40 more frames: true-motion MAE %.4f px (%d motions)' % (mae, n))
    assert n >= 30 and mae < 0.1


def test_the_residual_field_holds_what_the_rig_model_does_not(capsys):
    """A 1 px smooth image warp outside the lens family: the hybrid beats the rig model.

    At the scene's targets seen from random hand poses the exploration did not
    visit: the field holds the residual where targets have been seen in the images.
    """
    results = {}
    for arm in ('rig', 'hybrid'):
        rng = np.random.default_rng(45)
        rig = synthetic.SyntheticRig(noise=0.25, warp=1.0, warp_period=256.0)
        E_home = synthetic.home_pose()
        targets = synthetic.scene_targets(rng, E_home, rig, n=4)
        learner = VisuomotorLearner(mode=arm)
        explore(learner, rig, rng, E_home, targets, 200, np.random.default_rng(46))
        tests = scene_states(np.random.default_rng(47), rig, E_home, targets, 100)
        results[arm] = prediction_mae(learner, rig, tests, np.random.default_rng(48))
    with capsys.disabled():
        print('\nunder a 1 px warp, 200 frames: rig model %.3f px, hybrid %.3f px (%d motions)'
              % (results['rig'][0], results['hybrid'][0], results['hybrid'][1]))
    assert results['hybrid'][1] >= 80
    # Measured ratio 0.81 (0.347 / 0.427 px); margin 0.09.
    assert results['hybrid'][0] < 0.9 * results['rig'][0]


def state_of(learner):
    """Everything a refused frame must leave as it was."""
    return (repr(learner.stats), learner.tile_learner.tick, learner.tile_learner.visited.anonymous,
            [(f.serial, sorted(f.paired), f.states.tobytes()) for f in learner.queue],
            learner.store.keys.tobytes(), [b.theta.tobytes() for b in learner.banks],
            [b.sigma.tobytes() for b in learner.banks],
            None if learner.rig is None else
            {k: np.asarray(v).tobytes() for k, v in learner.rig.get_state().items()},
            None if learner.field is None else
            {k: np.asarray(v).tobytes() for k, v in learner.field.state().items()})


@pytest.mark.parametrize('mode', ['hybrid', 'extended'])
def test_a_refused_frame_leaves_the_learner_unchanged(mode):
    """Bad values change nothing; a frame whose tiles overflow the store is learned in part."""
    rng = np.random.default_rng(40)
    rig = synthetic.SyntheticRig()
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    learner = VisuomotorLearner(LearnerConfig(mode=mode, pairing='novel', tilings=32,
                                              capacity=128))
    refusals, over = 0, 0
    for k, E in enumerate(synthetic.explore_poses(rng, E_home, 60)):
        features = rig.observe(E, targets)
        if k % 7 == 3:
            before = state_of(learner)
            bad = dict(features)
            bad[0] = (np.nan, 1.0, 2.0, 3.0)
            with pytest.raises(ValueError):
                learner.observe(bad, E)
            with pytest.raises(ValueError):
                learner.observe(features, np.eye(4) * 2.0)
            assert state_of(learner) == before
            refusals += 2
        left_out = learner.tile_learner.samples_over_capacity
        learner.observe(features, E)   # never refused for the store's size
        over += learner.tile_learner.samples_over_capacity > left_out
        assert len(learner.store) <= 128
    print('\n%s: %d bad frames refused, each left the learner as it was; %d frames overflowed '
          'the store and were learned in part' % (mode, refusals, over))
    assert refusals == 18
    assert over > 0 or mode == 'hybrid'   # the hybrid holds no 4-D tiles


def test_confidence_rates_the_precision_weighted_parameters_it_returns():
    rng = np.random.default_rng(41)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    home_state, _ = rig.project(E_home, targets)
    learner = VisuomotorLearner(mode='extended')
    explore(learner, rig, rng, E_home, targets, 300, np.random.default_rng(42))
    checked = 0
    norm, references = learner.tile_learner.normalisation, learner.tile_learner.references
    for state in home_state:
        confidence = learner.confidence(state)
        assert np.array_equal(confidence.parameters, learner.parameters(state), equal_nan=True)
        if confidence.tiles.min() == 0:
            continue
        for c, bank in enumerate(learner.banks):
            slots = learner.store.find(learner.coder.keys(state[None])[0])
            used = slots[(slots >= 0) & bank.active[np.maximum(slots, 0)]]
            w = 1.0 / np.maximum(bank.noise[used], 1e-12)
            w = w / w.sum()
            psi = w @ bank.theta[used]
            assert np.allclose(norm.to_pixels @ visuomotor.theta_from_ratio_parameters(psi),
                               confidence.parameters[c], rtol=1e-10, atol=0.0)
            cov = np.einsum('t,tpq->pq', w * bank.noise[used], bank.sigma[used])
            p1 = (state[2 * c:2 * c + 2] - norm.centre) / norm.scale
            _, J, _ = visuomotor.ratio_prediction_jacobian(psi, references, p1)
            sigma = norm.scale * np.sqrt(np.einsum('mrp,pq,mrq->mr', J, cov, J).mean())
            assert confidence.sigma_px[c] == pytest.approx(sigma, rel=1e-9)
            checked += 1
    print('\nconfidence checked against an independent computation for %d state-cameras'
          % checked)
    assert checked >= 4


def test_save_and_load_keep_the_rig_model(tmp_path):
    rng = np.random.default_rng(43)
    rig = synthetic.SyntheticRig(noise=0.1)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    home_state, _ = rig.project(E_home, targets)
    learner = VisuomotorLearner(mode='hybrid')
    explore(learner, rig, rng, E_home, targets, 150, np.random.default_rng(44))
    path = str(tmp_path / 'hybrid.npz')
    learner.save(path)
    loaded = VisuomotorLearner(mode='hybrid')
    loaded.load(path)
    assert loaded.rig.observable == learner.rig.observable
    # The residual field comes back solved: the first frame's parameters do not pay for it.
    assert loaded.field.observations > 0 and loaded.field._solved is not None
    H = geometry.transform_from(geometry.rotation_from_rotvec([0.05, -0.1, 0.02]),
                                [0.02, 0.01, -0.03])
    for state in home_state:
        assert np.array_equal(loaded.parameters(state), learner.parameters(state))
        assert np.array_equal(loaded.predict(state, H), learner.predict(state, H))


def test_rig_confidences_of_many_states_equal_the_state_by_state_ones():
    rng = np.random.default_rng(49)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=6)
    learner = VisuomotorLearner(mode='hybrid')
    explore(learner, rig, rng, E_home, targets, 60, np.random.default_rng(50))
    states = np.array(list(rig.observe(E_home, targets, rng).values()))
    many = learner.rig_confidences(states)
    assert len(many) == len(states) == 6
    for state, batch in zip(states, many):
        one = learner.confidence(state)
        assert np.allclose(batch.parameters, one.parameters, rtol=1e-12, atol=0.0)
        assert np.allclose(batch.sigma_px, one.sigma_px, rtol=1e-12) and batch.value == one.value
        assert batch.coverage.tolist() == one.coverage.tolist()
    with pytest.raises(ValueError, match='rig mode'):
        VisuomotorLearner(mode='extended').rig_confidences(states)
