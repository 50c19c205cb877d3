"""Learner files (checkpoints) that must be refused: truncated, corrupted, foreign, pickles.

Every bad file raises ``ValueError`` with a message naming the problem, leaves
the learner loading it unchanged (its state arrays compared before/after) and
never runs code: a pickle whose unpickling would create a marker file is
refused and the marker never appears. The learner node starting on such a
file logs the error, counts it (``checkpoints_refused``), keeps the file as
``<path>.refused`` and starts fresh.
"""

import json
import os
import pickle
import zipfile

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter

from visuomotor_ros import synthetic
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_READY
from visuomotor_ros.core.learner import LearnerConfig, VisuomotorLearner
from visuomotor_ros.nodes.learner import LearnerNode

CONFIG = LearnerConfig(mode='extended', tilings=4, capacity=512, budget=2000, queue_length=16)


def model_state(learner):
    """Return every array of a learner's state: tiles, estimators, bootstrap data, queue."""
    held = np.flatnonzero(learner.store.keys >= 0)
    state = {'keys': learner.store.keys.copy(), 'last_used': learner.store.last_used.copy(),
             'tick': np.array(learner.tile_learner.tick),
             'rank1': np.array(learner.stats.rank1_updates)}
    for c, bank in enumerate(learner.banks):
        for name, value in bank.state(held).items():
            state['cam%d_%s' % (c, name)] = value.copy()
        for slot, entry in learner.tile_learner.buffers[c].items():
            count = min(entry.count, learner.config.bootstrap_max_samples)
            state['cam%d_boot_%d' % (c, slot)] = np.concatenate(
                [entry.samples[:count].ravel(), [entry.count]])
    state['queue'] = np.concatenate([np.concatenate([f.pose.ravel(), f.ids, f.states.ravel()])
                                     for f in learner.queue]) if learner.queue else np.zeros(0)
    return state


def assert_same_model(before, learner):
    """Assert ``learner``'s state equals the :func:`model_state` ``before`` (NaN == NaN)."""
    after = model_state(learner)
    assert sorted(before) == sorted(after)
    for name in before:
        np.testing.assert_array_equal(before[name], after[name], err_msg=name)


def trained_learner(frames=60, seed=1, config=CONFIG):
    """Return a learner that has learned from ``frames`` synthetic frames (some tiles ready)."""
    rng = np.random.default_rng(seed)
    rig = synthetic.SyntheticRig()
    home = np.array(WAM_READY)
    targets = synthetic.scene_targets(rng, forward_kinematics(home), rig, n=4)
    learner = VisuomotorLearner(config)
    for k in range(frames):
        q = home + (0.0 if k % 2 == 0 else rng.uniform(-0.12, 0.12, 7))
        pose = forward_kinematics(q)
        learner.observe(rig.observe(pose, targets), pose)
    learner.flush()
    return learner


@pytest.fixture(scope='module')
def saved(tmp_path_factory):
    """Return (path of a good learner file, its arrays, a different trained learner)."""
    path = str(tmp_path_factory.mktemp('model') / 'good.npz')
    trained_learner().save(path)
    with np.load(path, allow_pickle=False) as archive:
        arrays = {name: archive[name] for name in archive.files}
    other = trained_learner(frames=12, seed=5)
    assert other.tile_counts()[0] > 0
    return path, arrays, other


def refuses(path, learner, *words):
    """Assert ``learner.load(path)`` raises ValueError naming ``words``; learner unchanged."""
    before = model_state(learner)
    with pytest.raises(ValueError) as error:
        learner.load(path)
    for word in words:
        assert word in str(error.value), str(error.value)
    assert_same_model(before, learner)
    return str(error.value)


def write_arrays(path, arrays, **changes):
    """Write ``arrays`` with ``changes`` (None deletes an array) as an .npz file."""
    arrays = dict(arrays)
    for name, value in changes.items():
        if value is None:
            del arrays[name]
        else:
            arrays[name] = value
    with open(path, 'wb') as stream:
        np.savez(stream, **arrays)
    return path


def test_a_good_file_loads_and_equals_the_saved_learner(saved):
    path, arrays, other = saved
    learner = VisuomotorLearner(CONFIG)
    learner.load(path)
    reference = trained_learner()
    assert_same_model(model_state(reference), learner)
    assert learner.tile_counts()[0] == reference.tile_counts()[0] > 0


@pytest.mark.parametrize('fraction', [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated_files_are_refused(saved, tmp_path, fraction):
    path, _, other = saved
    data = open(path, 'rb').read()
    cut = tmp_path / 'cut.npz'
    cut.write_bytes(data[:int(len(data) * fraction)])
    refuses(str(cut), other, 'learner file')


def test_corrupted_bytes_are_refused_by_the_archive_checksums(saved, tmp_path):
    path, _, other = saved
    data = bytearray(open(path, 'rb').read())
    rng = np.random.default_rng(11)
    with zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
    chosen = [i for i in infos if i.filename in ('format_version.npy', 'config.npy', 'held.npy')]
    chosen += [infos[k] for k in rng.choice(len(infos), 4, replace=False)]
    for info in chosen:  # one flipped byte inside each chosen member's data
        header = data[info.header_offset:info.header_offset + 30]
        names, extra = (int.from_bytes(header[k:k + 2], 'little') for k in (26, 28))
        start = info.header_offset + 30 + names + extra
        where = int(rng.integers(start, start + info.compress_size))
        broken = bytearray(data)
        broken[where] ^= 0x5A
        target = tmp_path / ('flip_%s' % info.filename)
        target.write_bytes(bytes(broken))
        refuses(str(target), other, 'learner file')


def test_a_file_of_another_configuration_is_refused(saved, tmp_path):
    path, _, _ = saved
    other = trained_learner(frames=12, config=LearnerConfig(mode='extended', tilings=2,
                                                            capacity=512,
                                                            budget=2000, queue_length=16))
    message = refuses(path, other, 'another configuration', 'tilings')
    assert 'capacity' not in message


def test_pickles_are_refused_and_never_run(saved, tmp_path):
    _, arrays, other = saved
    marker = tmp_path / 'executed'

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), 'w'))

    raw = tmp_path / 'raw.pickle'
    raw.write_bytes(pickle.dumps({'format_version': Payload()}))
    refuses(str(raw), other, 'cannot read')
    objects = tmp_path / 'objects.npz'
    payload = np.empty(1, dtype=object)
    payload[0] = Payload()
    write_arrays(str(objects), arrays, tick=payload)
    refuses(str(objects), other, 'pickle')
    npy = tmp_path / 'single.npy'
    np.save(str(npy), payload, allow_pickle=True)
    refuses(str(npy), other, 'cannot read')
    assert not marker.exists(), 'unpickling ran code'


@pytest.mark.parametrize('change, words', [
    (dict(format_version=np.array(99)), ('format version 99',)),
    (dict(config=np.array('[1, 2]')), ('no configuration',)),
    (dict(config=np.array('{not json')), ('not a visuomotor learner file',)),
    (dict(format_version=None), ('not a visuomotor learner file',)),
    (dict(cam0_theta=None), ('missing array cam0_theta',)),
    (dict(held=np.array([-1])), ('corrupted',)),
    (dict(held=np.array([10 ** 6])), ('corrupted',)),
    (dict(keys=np.zeros(3, dtype=np.int64)), ('corrupted', 'keys')),
    (dict(tick=np.array(1.5)), ('corrupted', 'tick')),
    (dict(queue_poses=np.full((1, 4, 4), np.nan)), ('corrupted',)),
])
def test_inconsistent_or_foreign_arrays_are_refused(saved, tmp_path, change, words):
    _, arrays, other = saved
    refuses(write_arrays(str(tmp_path / 'bad.npz'), arrays, **change), other, *words)


def test_non_finite_parameters_of_a_bootstrapped_tile_are_refused(saved, tmp_path):
    _, arrays, other = saved
    for cam in (0, 1):
        active = np.flatnonzero(arrays['cam%d_active' % cam])
        assert len(active), 'the saved learner has bootstrapped tiles'
        theta = arrays['cam%d_theta' % cam].copy()
        theta[active[0], 3] = np.inf
        refuses(write_arrays(str(tmp_path / 'inf.npz'), arrays, **{'cam%d_theta' % cam: theta}),
                other, 'cam%d_theta' % cam, 'NaN or Inf')


def test_the_node_refuses_a_bad_checkpoint_keeps_it_aside_and_starts_fresh(saved, tmp_path):
    path, arrays, _ = saved
    bad = tmp_path / 'learner.npz'
    bad.write_bytes(open(path, 'rb').read()[:1000])
    leftover = tmp_path / '.learner.npz.abc123.tmp'  # left by a write that was killed
    leftover.write_bytes(b'partial')
    config = json.loads(str(arrays['config']))
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LearnerNode(context=context, parameter_overrides=[
            Parameter('mode', value=config['mode']),
            Parameter('tilings', value=config['tilings']),
            Parameter('checkpoint_path', value=str(bad))])
        try:
            values = {kv.key: kv.value for kv in node.diagnostics().values}
            assert values['checkpoints_refused'] == '1' and values['tiles_held'] == '0'
            assert not bad.exists() and (tmp_path / 'learner.npz.refused').exists()
            assert not leftover.exists()
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert not os.path.exists(str(bad)), 'nothing learned, nothing written on shutdown'
