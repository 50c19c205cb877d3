"""Learn the visuomotor function offline from a recorded bag; write a learner checkpoint.

Usage::

    python -m visuomotor_ros.learn_from_bag results/demo_bag.mcap -o learner.npz \
        [--params-file config/visuomotor.yaml] [--frames auto|learned|features]

The checkpoint is :meth:`VisuomotorLearner.save`'s file, which the learner
node loads from its ``checkpoint_path`` (the configuration must match: it is
read from the learner's section of the parameter file, as the node reads it).

Which frames are learned (``--frames``):

``learned``
    Exactly the frames the learner node learned while the bag was recorded:
    the node publishes ``visuomotor/parameters`` once for every frame it
    learns from, stamped with the frame's stamp and holding its states (the
    features, bit for bit). Their hand poses are the forward kinematics of
    the recorded joint states of the same stamp (nearest within the
    learner's ``pair_tolerance``, as the node pairs them). Replaying these
    gives the online model exactly.
``features``
    Every recorded ``features`` message with a joint state within the
    tolerance (a bag recorded without a learner, e.g. on the robot). The
    learner node drops frames while it is busy, so this is more data than
    the node saw.
``auto`` (default)
    ``learned`` if the bag holds the learner's parameters, else ``features``.

The stamps going back (the simulation restarted) clears the learner's queue,
as the node does on a time jump.
"""

import argparse
from dataclasses import fields, replace
import os
import sys

import numpy as np
import yaml

from visuomotor_ros.conversions import InvalidMessage, nanoseconds_from_stamp
from visuomotor_ros.core.learner import VisuomotorLearner
from visuomotor_ros.experiments.harness import Progress
from visuomotor_ros.interfaces import features_from_message, PARAMETERS, table_from_message
from visuomotor_ros.nodes.learner import learner_config, LearnerParams
from visuomotor_ros.nodes.poses import dh_table_from_params, hand_pose_from_message, nearest_pose
from visuomotor_ros.recording import read_messages

FRAME_SOURCES = ('auto', 'learned', 'features')


def node_parameters(path, node_name):
    """Return the ``ros__parameters`` a parameter file gives ``node_name`` (dict).

    Entries apply in file order: ``/**`` (every node), then ``/**/<name>``,
    ``<name>`` or ``/<name>``; later ones win, as the node sees them.
    """
    with open(path) as stream:
        document = yaml.safe_load(stream) or {}
    values = {}
    for key, entry in document.items():
        if key in ('/**', '/**/' + node_name, node_name, '/' + node_name):
            values.update((entry or {}).get('ros__parameters', {}))
    return values


def learner_params_from_file(path=None):
    """Return the :class:`LearnerParams` of the learner's section of a parameter file.

    Without a path: the defaults of the learner node.
    """
    params = LearnerParams()
    if path is None:
        return params
    values = node_parameters(path, 'learner')
    known = {item.name: item for item in fields(LearnerParams)}
    changes = {}
    for name, value in values.items():
        if name in known:
            changes[name] = tuple(value) if isinstance(known[name].default, tuple) else value
    return replace(params, **changes)


class PoseTrack:
    """Hand poses (FK of joint states) by stamp, looked up as the learner node pairs them."""

    def __init__(self, params):
        self.params, self.dh = params, dh_table_from_params(params)
        self.poses = {}  # stamp (ns) -> pose (4, 4), the first of a stamp kept
        self.refused = 0

    def add(self, message):
        """Add a ``sensor_msgs/JointState``; count a refused one."""
        try:
            pose = hand_pose_from_message(message, self.dh, self.params)
        except InvalidMessage:
            self.refused += 1
            return
        self.poses.setdefault(nanoseconds_from_stamp(message.header.stamp), pose)

    def lookup(self, stamp):
        """Return the pose (4, 4) nearest ``stamp`` (ns) within ``pair_tolerance``, or None."""
        found = nearest_pose(self.poses, stamp, int(self.params.pair_tolerance * 1e9))
        return None if found is None else found[1]


def frames_from_bag(path, params, source='auto', parameters_topic=None, features_topic=None,
                    joint_states_topic=None):
    """Return the frames to learn from a bag: a list of ``(stamp ns, features, pose (4, 4))``.

    In the order the learner node received them (the bag's order per topic).
    ``source`` as the module says ('auto', 'learned', 'features'); also returns
    the source used and the number of frames without a hand pose.

    Returns
    -------
    frames : list of tuple
    source : str
    unpaired : int
    """
    if source not in FRAME_SOURCES:
        raise ValueError('source must be one of %s, got %r' % (', '.join(FRAME_SOURCES), source))
    parameters_topic = _absolute(parameters_topic or params.parameters_topic)
    features_topic = _absolute(features_topic or params.features_topic)
    joint_states_topic = _absolute(joint_states_topic or params.joint_states_topic)
    poses = PoseTrack(params)
    learned, measured = [], []
    for topic, message, _ in read_messages(path, [parameters_topic, features_topic,
                                                  joint_states_topic]):
        if topic == joint_states_topic:
            poses.add(message)
        elif topic == parameters_topic:
            ids, values = table_from_message(message, PARAMETERS)
            learned.append((nanoseconds_from_stamp(message.header.stamp),
                            {int(i): v[:4].copy() for i, v in zip(ids, values)}))
        else:
            try:
                features = features_from_message(message, params.image_width,
                                                 params.image_height)
            except InvalidMessage:
                continue
            if features and len(features) <= params.max_targets:
                measured.append((nanoseconds_from_stamp(message.header.stamp), features))
    if source == 'auto':
        source = 'learned' if learned else 'features'
    chosen = learned if source == 'learned' else measured
    frames, unpaired = [], 0
    for stamp, features in chosen:
        pose = poses.lookup(stamp)
        if pose is None:
            unpaired += 1
            continue
        frames.append((stamp, features, pose))
    return frames, source, unpaired


def _absolute(topic):
    return topic if topic.startswith('/') else '/' + topic


def learn(frames, params, learner=None, progress=None):
    """Feed ``frames`` to a learner (a new one of ``params``' configuration); return it.

    A stamp not newer than the previous frame's clears the queue (a time
    jump: the queue's poses belong to the old timeline), as the node does.
    ``progress(done)`` is called after each frame.
    """
    learner = learner or VisuomotorLearner(learner_config(params))
    previous = None
    for k, (stamp, features, pose) in enumerate(frames):
        if previous is not None and stamp <= previous:
            learner.clear_queue()
        learner.observe(features, pose)
        previous = stamp
        if progress is not None:
            progress(k + 1)
    return learner


def checkpoint_difference(path_a, path_b):
    """Return the largest difference between two learner files' float arrays.

    Every array must have the same name, shape and (integer arrays) values,
    and NaN in the same places, else ``ValueError``; a tile's bootstrap
    buffer is compared up to its sample count (the rows beyond are unused
    memory).
    """
    with np.load(path_a) as a, np.load(path_b) as b:
        if sorted(a.files) != sorted(b.files):
            raise ValueError('the files hold different arrays')
        arrays = {name: (a[name], b[name]) for name in a.files}
    for cam in range(2):
        name = 'cam%d_boot_data' % cam
        counts = arrays['cam%d_boot_counts' % cam]
        if name in arrays and np.array_equal(*counts):
            arrays[name] = tuple(
                np.concatenate([d[:k] for d, k in zip(v, np.minimum(counts[0], v.shape[1]))])
                if len(v) else v for v in arrays[name])
    largest = 0.0
    for name, (x, y) in arrays.items():
        if x.shape != y.shape:
            raise ValueError('%s has shapes %s and %s' % (name, x.shape, y.shape))
        if x.dtype.kind == 'f':
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                raise ValueError('%s has NaN in other places' % name)
            if x.size:
                largest = max(largest, float(np.nanmax(np.abs(x - y), initial=0.0)))
        elif not np.array_equal(x, y):
            raise ValueError('%s differs' % name)
    return largest


def main(argv=None):
    """Learn from a bag and save the checkpoint; print what was learned."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('bag', help='the .mcap bag')
    parser.add_argument('-o', '--output', required=True, help='checkpoint to write (.npz)')
    parser.add_argument('--params-file', default=None,
                        help='parameter file whose learner section configures the learner '
                        '(default: the installed config/visuomotor.yaml)')
    parser.add_argument('--frames', choices=FRAME_SOURCES, default='auto',
                        help='which frames to learn (see the module help)')
    args = parser.parse_args(argv)
    if args.params_file is None:
        from visuomotor_ros.paths import share_file
        args.params_file = share_file('config', 'visuomotor.yaml')
    params = learner_params_from_file(args.params_file)
    frames, source, unpaired = frames_from_bag(args.bag, params, args.frames)
    if not frames:
        print('no frames to learn from in %s (%d without a hand pose)' % (args.bag, unpaired),
              file=sys.stderr)
        return 1
    progress = Progress('learn_from_bag', len(frames), unit='frame')
    learner = learn(frames, params, progress=progress)
    progress.close()
    learner.save(args.output)
    held, boot = learner.tile_counts()
    print('learned %d frames (%s; %d without a hand pose): %d rank-1 updates, %d tiles '
          '(bootstrapped %d/%d); written %s' % (
              len(frames), source, unpaired, learner.stats.rank1_updates, held, boot[0],
              boot[1], os.path.abspath(args.output)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
