"""The online learner against the exact parameters of a synthetic stereo rig."""

import copy
import dataclasses
import os

import numpy as np
import pytest

from visuomotor_ros import synthetic
from visuomotor_ros.core import geometry
from visuomotor_ros.core.bootstrap import BootstrapBuffers, BootstrapEntry
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.core.tile_learner import PendingSamples


def far_motions(rng, rig, E_home, targets, count, home_state, min_distance=70.0):
    """Random hand poses whose states stay visible and clear of the home state's tiles."""
    poses = []
    while len(poses) < count:
        E = E_home @ geometry.random_transform(rng, 0.3, 0.10)
        s, depth = rig.project(E, targets)
        if rig.visible(s, depth).all() and np.abs(s - home_state).max(axis=1).min() > min_distance:
            poses.append(E)
    return poses


def held_out(rng, rig, E_home, targets, count=60):
    return synthetic.held_out_motions(rng, rig, E_home, targets, count)


prediction_error = synthetic.prediction_error


@pytest.mark.parametrize('mode', ['extended', 'paper'])
def test_noise_free_state_is_learned_exactly(mode):
    rng = np.random.default_rng(10)
    rig = synthetic.SyntheticRig()
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=1)
    home_state, _ = rig.project(E_home, targets)
    learner = VisuomotorLearner(mode=mode, queue_length=64)
    for E in far_motions(rng, rig, E_home, targets, 80, home_state):
        learner.observe(rig.observe(E_home, targets), E_home)
        learner.observe(rig.observe(E, targets), E)
    confidence = learner.confidence(home_state[0])
    assert confidence.tiles.tolist() == [32, 32], 'every tile of the home state bootstrapped'
    error, failed = prediction_error(learner, home_state, held_out(rng, rig, E_home, targets))
    assert failed == 0 and error.max() < 1e-6, error
    truth = rig.true_parameters(E_home, targets[0])
    assert np.abs(learner.parameters(home_state[0]) - truth).max() < 1e-6 * np.abs(truth).max()


def explore(learner, rig, rng, E_home, targets, frames):
    updates = 0
    for E in synthetic.explore_poses(rng, E_home, frames):
        updates += learner.observe(rig.observe(E, targets, rng), E)
    return updates


def test_noisy_exploration_predicts_below_a_third_of_a_pixel(capsys):
    """Sec. VIII conditions: 0.25 px noise, 0.3 rad / 10 cm motions around home, 4 targets."""
    results = {}
    for mode in ('extended', 'paper'):
        rng = np.random.default_rng(11)
        rig = synthetic.SyntheticRig(noise=0.25)
        E_home = synthetic.home_pose()
        targets = synthetic.scene_targets(rng, E_home, rig, n=4)
        home_state, _ = rig.project(E_home, targets)
        learner = VisuomotorLearner(mode=mode, capacity=16384)
        updates = explore(learner, rig, rng, E_home, targets, 400)
        error = prediction_error(learner, home_state,
                                 held_out(np.random.default_rng(12), rig, E_home, targets))
        results[mode] = (updates, error)
    with capsys.disabled():
        for mode, (updates, error) in results.items():
            print('\n%s RLS: %d rank-1 updates, held-out MAE (Lx, Ly, Rx, Ry) = %s px, '
                  '%.1f %% of predictions impossible' % (mode, updates, np.round(error[0], 3),
                                                         100 * error[1]))
    extended, paper = results['extended'][1], results['paper'][1]
    assert extended[1] == 0.0 and extended[0].max() < 0.3
    assert paper[1] > 0.0 or paper[0].min() > extended[0].max()


def snapshot(learner):
    held = np.flatnonzero(learner.store.keys >= 0)
    return (learner.store.keys.copy(), [b.theta[held].copy() for b in learner.banks],
            [b.sigma[held].copy() for b in learner.banks], len(learner.queue),
            learner.stats.rank1_updates, learner.tile_learner.tick)


def same(a, b):
    return (np.array_equal(a[0], b[0]) and all(np.array_equal(x, y) for x, y in zip(a[1], b[1]))
            and all(np.array_equal(x, y) for x, y in zip(a[2], b[2])) and a[3:] == b[3:])


@pytest.fixture(scope='module')
def trained():
    rng = np.random.default_rng(13)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=2)
    learner = VisuomotorLearner(mode='extended', capacity=4096, queue_length=24)
    explore(learner, rig, rng, E_home, targets, 120)
    home_state, _ = rig.project(E_home, targets)
    return learner, rig, rng, E_home, targets, home_state


@pytest.mark.parametrize('features, pose, message', [
    ({0: (1.0, 2.0, np.nan, 4.0)}, np.eye(4), 'NaN'),
    ({0: (1.0, 2.0, 3.0)}, np.eye(4), 'shape'),
    ({'a': (1.0, 2.0, 3.0, 4.0)}, np.eye(4), 'integers'),
    ({0.5: (1.0, 2.0, 3.0, 4.0)}, np.eye(4), 'integers'),
    ([(1.0, 2.0, 3.0, 4.0)], np.eye(4), 'mapping'),
    ({0: (1.0, 2.0, 3.0, 4.0)}, np.diag([2.0, 1.0, 1.0, 1.0]), 'rigid'),
    ({0: (1.0, 2.0, 3.0, 4.0)}, np.full((4, 4), np.inf), 'NaN'),
    ({0: (1.0, 2.0, 3.0, 4.0)}, np.eye(3), 'shape'),
    ({0: (1e12, 2.0, 3.0, 4.0)}, np.eye(4), 'range'),
])
def test_bad_input_is_refused_and_leaves_the_learner_unchanged(trained, features, pose, message):
    learner = trained[0]
    before = snapshot(learner)
    with pytest.raises(ValueError, match=message):
        learner.observe(features, pose)
    assert same(before, snapshot(learner))


def test_budget_queue_and_pixel_threshold(trained):
    learner, rig, rng, E_home, targets, _ = trained
    frame = rig.observe(E_home, targets, rng)
    learner.observe(frame, E_home)
    queued = len(learner.queue)
    assert learner.observe(frame, E_home) == 0, 'an unchanged frame teaches nothing'
    assert len(learner.queue) == queued
    assert len(learner.queue) <= learner.config.queue_length
    assert len(learner.store) <= learner.config.capacity


@pytest.mark.parametrize('budget', [600, 2000, 6000])
def test_budget_caps_every_frame_deferred_flushes_included(trained, budget):
    # The trained learner's tiles are bootstrapped, so the frames make rank-1
    # updates (and defer some): the cap must hold for every one of 300 frames.
    learner, rig, _, E_home, targets, _ = trained
    capped = copy.deepcopy(learner)
    capped.config = dataclasses.replace(capped.config, budget=budget)
    rng = np.random.default_rng(budget)
    counts, waiting = [], []
    for E in synthetic.explore_poses(rng, E_home, 300):
        counts.append(capped.observe(rig.observe(E, targets, rng), E))
        waiting.append(2 * sum(len(pending) for pending in capped.tile_learner.pending))
    counts = np.array(counts)
    # The rows left waiting stay bounded: at most max_delay + 1 budgets (after the
    # trained learner's own backlog, made with budget 20 000, has drained).
    assert max(waiting[20:]) <= (capped.config.max_delay + 1) * budget, max(waiting[20:])
    print('budget %d: %d of 300 frames updated, max %d, mean %.0f rank-1 updates per frame; '
          'at most %d rows waiting (bound %d)'
          % (budget, np.count_nonzero(counts), counts.max(), counts.mean(), max(waiting[20:]),
             (capped.config.max_delay + 1) * budget))
    assert counts.max() <= budget
    assert np.count_nonzero(counts) >= 150 and counts.max() >= budget // 2, 'the cap must bite'


def test_capacity_bounds_memory_by_evicting_old_tiles():
    rng = np.random.default_rng(14)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=2)
    learner = VisuomotorLearner(mode='extended', capacity=512, queue_length=8, tilings=8)
    explore(learner, rig, rng, E_home, targets, 150)
    assert len(learner.store) <= 512 and learner.store.evictions > 0
    home_state, _ = rig.project(E_home, targets)
    assert learner.confidence(home_state[0]).tiles.min() > 0, 'hot tiles survive eviction'


def test_a_frame_needing_more_tiles_than_the_store_learns_what_fits():
    """A store smaller than one frame's samples need: the frame is learned in part, not refused."""
    rng = np.random.default_rng(16)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=4)
    learner = VisuomotorLearner(mode='extended', capacity=256, queue_length=8, tilings=8)
    over, updates = [], 0
    for E in synthetic.explore_poses(rng, E_home, 120):
        before = learner.tile_learner.samples_over_capacity
        updates += learner.observe(rig.observe(E, targets, rng), E)   # never raises
        over.append(learner.tile_learner.samples_over_capacity - before)
        assert len(learner.store) <= 256
    print('frames over the store: %d of %d (%d samples left out); %d rank-1 updates, '
          '%d evictions' % (np.count_nonzero(over), len(over), sum(over), updates,
                            learner.store.evictions))
    # measured: 30 frames over, 370 samples left out, 7 692 updates (a refused frame: none)
    assert np.count_nonzero(over) >= 20, 'the store must be too small for many frames'
    assert updates > 5000 and learner.store.evictions > 0
    assert learner.stats.frames == 120


def test_bootstrap_buffers_never_outgrow_the_store():
    """The pooled bootstrap buffers grow to one per slot at most, within the stated bound."""
    rng = np.random.default_rng(15)
    rig = synthetic.SyntheticRig(noise=0.25)
    E_home = synthetic.home_pose()
    targets = synthetic.scene_targets(rng, E_home, rig, n=2)
    capacity = 160  # growing by half from 128 buffers would give 192
    learner = VisuomotorLearner(mode='extended', capacity=capacity, queue_length=8, tilings=8)
    bound = learner.memory_bound_bytes()
    rows = []
    for E in synthetic.explore_poses(rng, E_home, 120):
        learner.observe(rig.observe(E, targets, rng), E)
        rows.append(max(len(pool.count) for pool in learner.tile_learner.buffers))
        held = sum(pool.data.nbytes + pool.count.nbytes + pool.checked.nbytes
                   for pool in learner.tile_learner.buffers)
        assert held <= bound
    print('bootstrap buffer rows: max %d of %d slots; evictions %d'
          % (max(rows), capacity, learner.store.evictions))
    assert max(rows) == capacity and learner.store.evictions > 0, 'the pool must reach the cap'


def test_confidence_grows_with_learning(trained):
    learner, _, _, _, _, home_state = trained
    fresh = VisuomotorLearner(LearnerConfig(mode='extended', queue_length=24))
    empty = fresh.confidence(home_state[0])
    assert empty.value == 0.0 and np.isinf(empty.sigma_px).all() and empty.tiles.sum() == 0
    with pytest.raises(ValueError, match='no bootstrapped tile'):
        fresh.predict(home_state[0], np.eye(4))
    learned = learner.confidence(home_state[0])
    assert learned.value > 0.5 and np.all(learned.sigma_px < 0.5) and learned.tiles.min() == 32


def test_save_load_round_trip(trained, tmp_path):
    learner, rig, rng, E_home, targets, home_state = trained
    path = str(tmp_path / 'model.npz')
    learner.save(path)
    assert os.listdir(tmp_path) == ['model.npz'], 'no temporary file is left behind'
    copy = VisuomotorLearner(learner.config)
    copy.load(path)
    assert np.array_equal(copy.parameters(home_state[0]), learner.parameters(home_state[0]))
    assert len(copy.queue) == len(learner.queue)
    E = E_home @ geometry.random_transform(rng, 0.2, 0.05)
    frame = rig.observe(E, targets, rng)
    assert copy.observe(frame, E) == learner.observe(frame, E)
    assert np.array_equal(copy.parameters(home_state[1]), learner.parameters(home_state[1]))


def test_load_refuses_bad_files_and_keeps_the_model(trained, tmp_path):
    learner = trained[0]
    path = str(tmp_path / 'model.npz')
    learner.save(path)
    before = snapshot(learner)
    truncated = tmp_path / 'truncated.npz'
    truncated.write_bytes(open(path, 'rb').read()[:5000])
    with pytest.raises(ValueError, match='cannot read'):
        learner.load(str(truncated))
    garbage = tmp_path / 'garbage.npz'
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match='cannot read'):
        learner.load(str(garbage))
    pickled = tmp_path / 'pickle.npz'
    evil = np.array([{'evil': 1}], dtype=object)
    np.savez(str(pickled), format_version=np.array(1), config=evil)
    with pytest.raises(ValueError, match='cannot read|not a visuomotor'):
        learner.load(str(pickled))
    other = VisuomotorLearner(LearnerConfig(mode='extended', tilings=16, queue_length=24))
    with pytest.raises(ValueError, match='another configuration.*tilings'):
        other.load(path)
    assert same(before, snapshot(learner))


def test_failed_save_keeps_the_previous_file(trained, tmp_path, monkeypatch):
    learner = trained[0]
    path = tmp_path / 'model.npz'
    learner.save(str(path))
    good = path.read_bytes()

    def broken(stream, **arrays):
        stream.write(b'partial')
        raise OSError('disk full')

    monkeypatch.setattr(np, 'savez', broken)
    with pytest.raises(OSError, match='disk full'):
        learner.save(str(path))
    assert path.read_bytes() == good
    assert os.listdir(tmp_path) == ['model.npz']


def test_config_validation():
    with pytest.raises(ValueError, match='mode'):
        LearnerConfig(mode='magic')
    with pytest.raises(ValueError, match='tile_widths'):
        LearnerConfig(mode='extended', tile_widths=(32, 32, 32))
    with pytest.raises(ValueError, match='capacity'):
        LearnerConfig(mode='extended', capacity=8, tilings=32)
    with pytest.raises(ValueError, match='forgetting'):
        LearnerConfig(mode='extended', forgetting=0.0)


def test_deferred_samples_are_due_by_block_or_delay_and_the_oldest_first_within_a_limit():
    rng = np.random.default_rng(16)
    pending = PendingSamples.empty().added(np.array([3, 3, 5]), rng.normal(size=(3, 16)), 1,
                                           np.zeros(0, dtype=np.int64))
    first = pending.samples.copy()
    # Slot 5 was evicted and re-used: its waiting sample goes.
    pending = pending.added(np.array([3, 7]), rng.normal(size=(2, 16)), 2, np.array([5]))
    assert pending.slots.tolist() == [3, 3, 3, 7] and pending.ticks.tolist() == [1, 1, 2, 2]
    np.testing.assert_array_equal(pending.samples[:2], first[:2])
    assert pending.due(2, 3, 4).tolist() == [True, True, True, False], 'a full block of 3'
    assert pending.due(5, 8, 4).tolist() == [True, True, True, False], 'slot 3 waited 4 frames'
    assert pending.due(6, 8, 4).tolist() == [True] * 4
    assert pending.due(6, 8, 4, limit=5).tolist() == [True, True, False, False], 'oldest first'
    assert pending.due(None, 8, 4, limit=0).tolist() == [False] * 4
    rest = pending.select(~pending.due(2, 3, 4))
    assert rest.slots.tolist() == [7] and len(rest) == 1


def test_bootstrap_buffers_give_and_take_named_entries():
    buffers = BootstrapBuffers(capacity=4, size=32)
    samples = np.random.default_rng(17).normal(size=(20, 16))
    buffers[2] = BootstrapEntry(samples, 25, 16)
    assert 2 in buffers and 1 not in buffers and len(buffers) == 1
    entry = buffers[2]
    assert (entry.count, entry.checked) == (25, 16) and entry.samples.shape == (32, 16)
    np.testing.assert_array_equal(entry.samples[:20], samples)
    assert buffers.received(np.array([2])).tolist() == [25]
    [(group, inverse, held)] = buffers.checked_samples(np.array([2]))
    assert group.tolist() == [2] and held.shape == (1, 16, 16), 'held samples, a multiple of 16'
    assert inverse.tolist() == [0]
    assert [slot for slot, _ in buffers.items()] == [2]
    buffers.remove([2, 3])
    assert len(buffers) == 0
    with pytest.raises(KeyError):
        buffers[2]


def _pair_one_by_one(queue, frame, config):
    """Pair ``frame`` partner by partner (np.intersect1d): the rules, for comparison."""
    from visuomotor_ros.core import pairing, visuomotor
    partners = [old for old in queue.frames
                if not (config.pairing == 'novel' and old.serial in frame.paired)]
    if not partners:
        return [], 0
    H = np.matmul(geometry.invert_transform(np.stack([old.pose for old in partners])),
                  frame.pose)
    score = pairing.excitation(H, config.excitation_length)
    phi = np.stack([visuomotor.motion_features(H),
                    visuomotor.motion_features(geometry.invert_transform(H))], axis=1)
    budget, cost, skipped, pairs = config.budget, 4 * config.tilings, 0, []
    for p in np.argsort(-score, kind='stable').tolist():
        old = partners[p]
        if score[p] < config.min_excitation:
            skipped += len(old.ids)
            continue
        if budget < cost:
            break
        common, i_new, i_old = np.intersect1d(frame.ids, old.ids, return_indices=True)
        if not len(common):
            continue
        if config.pairing == 'novel':
            frame.paired.add(old.serial)
            old.paired.add(frame.serial)
        new, was = frame.states[i_new], old.states[i_old]
        change = np.hypot(new[:, 0::2] - was[:, 0::2], new[:, 1::2] - was[:, 1::2])
        for c in range(2):
            moved = np.flatnonzero(change[:, c] >= config.min_pixel_change)
            skipped += len(common) - len(moved)
            moved = moved[:max(budget // cost, 0)]
            budget -= cost * len(moved)
            if len(moved):
                cam = slice(2 * c, 2 * c + 2)
                pairs.append((c, np.stack([new[moved], was[moved]], axis=1), phi[p],
                              np.stack([new[moved, cam], was[moved, cam]], axis=1),
                              np.stack([was[moved, cam], new[moved, cam]], axis=1)))
    return pairs, skipped


def test_pairing_equals_the_partner_by_partner_rules_on_random_queues():
    from visuomotor_ros.core.pairing import QueuedFrame, VisitedQueue
    rng = np.random.default_rng(11)
    reached = {'budget': 0, 'below_excitation': 0, 'unmoved': 0, 'no_common': 0}
    for trial in range(300):
        config = LearnerConfig(budget=int(rng.choice([256, 2000, 100000])), tilings=8,
                               pairing=str(rng.choice(['novel', 'all'])),
                               min_excitation=float(rng.choice([0.0, 0.05])),
                               min_pixel_change=float(rng.choice([0.5, 6.0])))
        frames = []
        for k in range(int(rng.integers(1, 12))):
            ids = np.flatnonzero(rng.random(8) < 0.5)
            states = 320.0 + rng.normal(scale=8.0, size=(len(ids), 4))
            pose = geometry.random_transform(rng, 0.2, 0.05)
            frames.append(QueuedFrame(pose, ids, states, serial=k,
                                      paired=set(rng.choice(k + 1, size=2).tolist())))
        queue, twin = VisitedQueue(), VisitedQueue()
        queue.frames = frames[:-1]
        twin.frames = copy.deepcopy(frames[:-1])
        frame, frame_twin = frames[-1], copy.deepcopy(frames[-1])
        if not len(frame.ids):
            continue
        pairs, skipped = queue.pair(frame, config)
        expected, expected_skipped = _pair_one_by_one(twin, frame_twin, config)
        assert skipped == expected_skipped and len(pairs) == len(expected)
        for got, want in zip(pairs, expected):
            assert got.camera == want[0]
            for a, b in zip((got.starts, got.phi, got.before, got.after), want[1:]):
                assert np.array_equal(a, b)
        assert frame.paired == frame_twin.paired
        assert [f.paired for f in queue.frames] == [f.paired for f in twin.frames]
        used = sum(4 * config.tilings * len(p.starts) for p in pairs)
        reached['budget'] += used + 4 * config.tilings > config.budget
        reached['below_excitation'] += skipped > 0 and config.min_excitation > 0
        reached['unmoved'] += skipped > 0 and config.min_pixel_change > 1
        reached['no_common'] += any(not len(np.intersect1d(frame.ids, f.ids))
                                    for f in queue.frames)
    print('pairing cases reached: %s of 300 queues' % reached)
    assert min(reached.values()) >= 30
