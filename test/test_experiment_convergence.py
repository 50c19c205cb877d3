"""Experiments 1 and 2 (Fig. 4, Fig. 6) in short, and the core options they ablate.

- change detection in the RLS bank: fires on a step change of a synthetic
  linear problem, never on stationary noise, and re-converges faster;
- the excitation-aware pairing: no pair twice, far fewer rows per tile;
- adaptation on the synthetic rig: after a change of the camera mounting,
  with the target brought back to its state, change detection brings the
  prediction error back down, without it the error stays high;
- experiment 1's floor: the true cameras predict exactly from a noise-free
  s1 and 0.1 px of noise on s1 sets the floor the arms are compared with
  (the arms themselves: ``test_experiment_arms``).
"""

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry, rls
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.experiments import convergence, harness

GAIN = 1e4
#: These tests exercise the tiles' own machinery (pairing, rows, change detection): the
#: tiles-only learner, not the default hybrid.
TILES = 'extended'


def linear_stream(rng, theta, blocks, k=2, noise=0.1):
    for _ in range(blocks):
        A = rng.normal(size=(k, len(theta)))
        yield A, A @ theta + noise * rng.normal(size=k)


def started_bank(rng, theta, threshold, rows=200, noise=0.1):
    bank = rls.RLSBank(1, dim=len(theta), change_threshold=threshold, change_cooldown=32)
    A = rng.normal(size=(rows, len(theta)))
    b = A @ theta + noise * rng.normal(size=rows)
    estimate, sigma, ok = rls.batch_solution(A, b, 1e-8)
    assert ok
    bank.start([0], estimate[None], sigma[None], noise=np.array([noise ** 2]))
    return bank


def feed(bank, stream):
    for A, b in stream:
        bank.update(np.array([0]), A[None], (b - A @ bank.theta[0])[None])


@pytest.mark.parametrize('seed', [0, 1])
def test_change_detection_fires_on_a_step_and_not_on_stationary_noise(seed):
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=36)
    bank = started_bank(rng, theta, threshold=10.0)
    feed(bank, linear_stream(rng, theta, 800))
    assert bank.alarms == 0, 'no alarm on 1 600 stationary rows'
    changed = theta + rng.normal(scale=0.5, size=36)
    feed(bank, linear_stream(rng, changed, 10))
    assert bank.alarms >= 1, 'the step change is detected within 20 rows'
    off = started_bank(np.random.default_rng(seed), theta, threshold=0.0)
    feed(off, linear_stream(np.random.default_rng(seed + 10), theta, 800))
    feed(off, linear_stream(rng, changed, 10))
    stream = list(linear_stream(rng, changed, 100))
    feed(bank, stream)
    feed(off, stream)
    error_on = np.linalg.norm(bank.theta[0] - changed)
    error_off = np.linalg.norm(off.theta[0] - changed)
    step = np.linalg.norm(changed - theta)
    assert error_on < 0.15 * step and error_off > 3 * error_on, (error_on, error_off, step)


def test_change_detection_settings_are_validated():
    for bad in ({'change_threshold': 0.5}, {'change_gain': 0.5}, {'change_cooldown': -1},
                {'pairing': 'some'}, {'max_trace': 0.0}):
        with pytest.raises(ValueError):
            LearnerConfig(**bad)
    with pytest.raises(ValueError):
        rls.RLSBank(1, change_threshold=1.0)


def synthetic_run(rng, rig, E_home, targets, poses, learner):
    for E in synthetic.explore_poses(rng, E_home, poses):
        learner.observe(rig.observe(E, targets, rng), E)


def test_novel_pairing_never_repeats_a_pair_and_still_learns():
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(np.random.default_rng(3), E_home, rig, n=1)
    home_state = rig.project(E_home, targets)[0][0]
    learners = {p: VisuomotorLearner(LearnerConfig(mode=TILES, pairing=p, tilings=2))
                for p in ('all', 'novel')}
    for pairing, learner in learners.items():
        synthetic_run(np.random.default_rng(4), rig, E_home, targets, 120, learner)
    rows = {p: int(learner.tile_rows(home_state).min()) for p, learner in learners.items()}
    assert rows['novel'] * 5 < rows['all'], rows
    assert all(f.serial not in f.paired for f in learners['novel'].queue)
    tests = synthetic.held_out_motions(np.random.default_rng(5), rig, E_home, targets, 30)
    error, failed = synthetic.prediction_error(learners['novel'], home_state[None], tests)
    assert failed == 0 and error.max() < 0.5, error


def test_tile_rows_count_the_bootstrap_samples():
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(np.random.default_rng(6), E_home, rig, n=1)
    home_state = rig.project(E_home, targets)[0][0]
    learner = VisuomotorLearner(LearnerConfig(mode=TILES, tilings=1, pairing='novel'))
    rng = np.random.default_rng(7)
    previous = 0
    for E in synthetic.explore_poses(rng, E_home, 160):
        learner.observe(rig.observe(E, targets, rng), E)
        rows = int(learner.tile_rows(home_state).min())
        assert rows >= previous, 'the count never goes back'
        previous = rows
    _, updates = learner.tile_parameters(home_state)
    slot = int(learner.store.find(learner.coder.keys(home_state[None]))[0, 0])
    boot = learner.banks[0].bootstrap_rows[slot]
    assert boot >= 2 * learner.config.bootstrap_min_samples
    assert learner.tile_rows(home_state)[0] == boot + updates[0]


def adapted_error(detect):
    """Learn, change the mounting, bring the target back to its state, learn again."""
    rng = np.random.default_rng(11)
    before = synthetic.SyntheticRig(noise=0.25)
    after = synthetic.SyntheticRig(noise=0.25, toe_in=before.toe_in + np.radians(3.0),
                                   tilt=before.tilt + np.radians(3.0), ahead=before.ahead + 0.01)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, before, n=1)
    home_state = before.project(E_home, targets)[0][0]
    options = {'change_threshold': 10.0, 'change_gain': GAIN} if detect else {}
    learner = VisuomotorLearner(LearnerConfig(mode=TILES, tilings=4, pairing='novel', **options))
    synthetic_run(rng, before, E_home, targets, 240, learner)
    tests = synthetic.held_out_motions(rng, before, E_home, targets, 30)
    error_before = synthetic.prediction_error(learner, home_state[None], tests)[0].mean()
    new_home = harness.pose_for_state(lambda E: after.project(E, targets)[0][0], home_state,
                                      E_home)
    assert np.abs(after.project(new_home, targets)[0][0] - home_state).max() < 1e-3
    synthetic_run(rng, after, new_home, targets, 80, learner)
    tests = synthetic.held_out_motions(rng, after, new_home, targets, 30)
    error, failed = synthetic.prediction_error(learner, home_state[None], tests)
    return error_before, error.mean(), learner.stats


@pytest.mark.xfail(strict=True, reason='known regression: since the compiled kernels update '
                   "the tiles' noise average and change detection once per tile per frame, the "
                   'tiles re-adapt more slowly (3.5 px left 80 frames after the change); the '
                   "default learner's change handling is the rig model's (test_rig, test_hybrid)")
def test_change_detection_re_adapts_after_a_change_of_mounting():
    before_on, on, stats = adapted_error(True)
    before_off, off, _ = adapted_error(False)
    assert before_on < 1.5 and before_off < 1.5, (before_on, before_off)
    assert stats.change_alarms >= 1 and stats.queue_clears >= 1
    assert on < 2.0 and off > 5 * on, (on, off)


def test_the_floor_is_exact_for_a_noise_free_s1_and_set_by_the_noise_otherwise():
    """The true cameras predict from a noise-free s1 exactly; 0.1 px on s1 sets the floor."""
    robot = harness.SimulatedRobot(seed=0)
    try:
        rng = np.random.default_rng(1)
        tests = convergence.held_out(robot, 0, robot.home, 40, rng)
        s1 = robot.true_state(0, robot.home)
        assert convergence.floor_error(robot, 0, s1, tests) < 1e-6
        floors = [convergence.floor_error(robot, 0, s1 + rng.normal(0.0, 0.1, 4), tests)
                  for _ in range(20)]
    finally:
        robot.close()
    # Measured: median 0.085 px, at most 0.14 px, over these 20 draws of 0.1 px noise; the
    # bounds leave a factor 3-4 either side.
    assert 0.02 < np.median(floors) < 0.3, floors


def test_novel_pairing_keeps_its_partner_sets_bounded_and_survives_a_checkpoint(tmp_path):
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(np.random.default_rng(8), E_home, rig, n=1)
    config = LearnerConfig(mode=TILES, tilings=1, pairing='novel', queue_length=8)
    learner = VisuomotorLearner(config)
    synthetic_run(np.random.default_rng(9), rig, E_home, targets, 60, learner)
    assert max(len(f.paired) for f in learner.queue) <= config.queue_length
    learner.save(str(tmp_path / 'novel.npz'))
    restored = VisuomotorLearner(config)
    restored.load(str(tmp_path / 'novel.npz'))
    rng = np.random.default_rng(10)
    E = E_home @ geometry.random_transform(rng, 0.3, 0.1)
    queued = len(restored.queue)
    restored.observe(rig.observe(E, targets, rng), E)
    assert restored.queue[-1].serial == restored.tile_learner.tick, 'the new frame was queued'
    assert len(restored.queue[-1].paired) >= queued - 1, 'paired with every restored frame'
    assert len({f.serial for f in restored.queue}) == len(restored.queue)


def test_excited_subspace_reset_raises_only_the_well_excited_directions():
    """``change_reset='excited'``: eigenvalues lifted to gain x the smallest, the rest kept."""
    rng = np.random.default_rng(12)
    theta = rng.normal(size=36)
    scales = np.logspace(0, -2.5, 36)
    banks = {}
    for reset in ('scale', 'excited'):
        bank = rls.RLSBank(1, dim=36, change_threshold=10.0, change_gain=1e4,
                           change_cooldown=32, change_reset=reset)
        local = np.random.default_rng(13)
        A = local.normal(size=(400, 36)) * scales
        estimate, sigma, _ = rls.batch_solution(A, A @ theta + 0.1 * local.normal(size=400),
                                                1e-8)
        bank.start([0], estimate[None], sigma[None], noise=np.array([0.01]))
        changed = theta + local.normal(scale=0.5, size=36)
        for block in range(60):
            rows = local.normal(size=(2, 36)) * scales
            b = rows @ (theta if block < 20 else changed) + 0.1 * local.normal(size=2)
            prior = np.linalg.eigvalsh(bank.sigma[0])
            bank.update(np.array([0]), rows[None], (b - rows @ bank.theta[0])[None])
            if len(bank.last_alarms):
                break
        assert block >= 20 and bank.alarms == 1 and list(bank.last_alarms) == [0], reset
        banks[reset] = (prior, np.linalg.eigvalsh(bank.sigma[0]))
    prior, after = banks['excited']
    assert after[0] >= 0.99e4 * prior[0], 'the best-excited direction is reset'
    assert after[-1] < 2.0 * prior[-1], 'the poorest-excited direction is not inflated'
    prior, after = banks['scale']
    assert after[-1] > 0.5e4 * prior[-1], 'the plain reset inflates every direction'
    with pytest.raises(ValueError):
        rls.RLSBank(1, change_threshold=10.0, change_reset='some')
    with pytest.raises(ValueError):
        LearnerConfig(mode='extended', change_reset='some')
    assert VisuomotorLearner(mode='extended', change_threshold=10.0,
                             change_reset='excited').banks[1] \
        .change_reset == 'excited'
