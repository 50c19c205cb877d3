"""Property-based fuzzing of the tracker's and the learner's subscription callbacks.

Each node is built once per module, in-process, and its callbacks are called
directly with generated messages: well-formed ones with wild values, and
malformed ones (wrong encodings, steps, sizes, layouts, field types, joint
names, quaternions, frames, stamps jumping anywhere). No exception may
escape a callback; afterwards the buffers stay within their caps and the
learner's model changes only when a frame was actually learned from.
Derandomised (hypothesis' fixed seed): runs are repeatable. The examples of
all tests add up to :data:`TOTAL` (>= 5 000) generated inputs. Each test counts
the inputs the node took (no refusal counted; for paired frames: learned from),
those whose handling reached the checks of an accepted input
(``fuzzing.Reach``); the last test requires at least half of each test's.
"""

import time

from conftest import node_of
from fuzzing import check_all, mostly, Reach
from geometry_msgs.msg import PoseStamped
from hypothesis import example, given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import rclpy
from sensor_msgs.msg import Image, JointState, PointField
from test_bad_input_tracker import CENTRES, LEFT, RIGHT

from visuomotor_ros import synthetic
from visuomotor_ros.conversions import stamp_from_nanoseconds
from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
from visuomotor_ros.interfaces import features_message
from visuomotor_ros.nodes.learner import LearnerNode
from visuomotor_ros.nodes.tracker import TrackerNode

EXAMPLES = {'images': 1500, 'ssd_images': 400, 'init': 400, 'features': 1400, 'joints': 700,
            'poses': 500, 'frames': 200}
TOTAL = sum(EXAMPLES.values())
assert TOTAL >= 5000
seen = dict.fromkeys(EXAMPLES, 0)
reach = {name: Reach(name) for name in EXAMPLES}


def refusals(node):
    """Return the number of inputs the node refused so far (not those left without a partner).

    An image or a feature table dropped because its partner (the other
    camera's image, the hand pose) never came, or because later ones came
    while it waited, is counted when a later input arrives: it says nothing
    about the input at hand.
    """
    return sum(n for kind, n in node.log.counts.items() if not kind.endswith('_unpaired')
               and kind not in ('images_buffer_full', 'frames_dropped'))


def fuzz(name):
    """Return the hypothesis settings of fuzz test ``name`` (seeded, no database)."""
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True,
                    database=None, suppress_health_check=list(HealthCheck))


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
wild_stamps = st.one_of(st.integers(0, 2 ** 31 - 1).map(lambda s: s * 1_000_000_000),
                        st.integers(0, 2 ** 62), st.just(0))
newest = {'stamp': 0}


def fresh(step):
    """Return a stamp after every earlier fresh one and not ahead of the wall clock (ns)."""
    newest['stamp'] = max(newest['stamp'] + step, time.time_ns() - 50_000_000)
    return newest['stamp']


#: Mostly fresh stamps (in order, near the nodes' clock), else anywhere.
stamps = mostly(st.integers(1, 1_000_000).map(fresh), wild_stamps)
texts = st.text(max_size=12)


@pytest.fixture(scope='module')
def trackers():
    made = [node_of(TrackerNode, pair_buffer=4),
            node_of(TrackerNode, method='ssd', pair_buffer=4,
                    initial_points=[30.0, 30.0, 18.0, 30.0, 80.0, 85.0, 68.0, 85.0])]
    yield made[0][1], made[1][1]
    for context, node in made:
        node.destroy_node()
        rclpy.shutdown(context=context)


@pytest.fixture(scope='module')
def learners():
    small = dict(mode='extended', tilings=2, capacity=256, budget=300, queue_length=8,
                 pose_buffer=20)
    made = [node_of(LearnerNode, **small), node_of(LearnerNode, pose_source='pose', **small)]
    yield made[0][1], made[1][1]
    for context, node in made:
        node.destroy_node()
        rclpy.shutdown(context=context)


# -- images ----------------------------------------------------------------------------------

@st.composite
def images(draw):
    """Return an Image: pixels of the discs scene or noise, then maybe a broken field."""
    message = Image()
    stamp = draw(stamps)
    message.header.stamp = stamp_from_nanoseconds(stamp)
    message.header.frame_id = draw(st.sampled_from(['left', '', 'x' * 40]))
    kind = draw(st.sampled_from(['scene'] * 5 + ['noise'] * 2 + ['small', 'raw']))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    if kind == 'raw':
        message.encoding = draw(st.sampled_from(['rgb8', 'bgr8', 'mono8', '16UC1', 'rgba8', '']))
        message.height, message.width = draw(st.integers(0, 40)), draw(st.integers(0, 40))
        message.step = draw(st.integers(0, 200))
        message.data = rng.integers(0, 256, draw(st.integers(0, 4000)), dtype=np.uint8).tobytes()
        return message
    if kind == 'scene':
        pixels = (LEFT if rng.random() < 0.5 else RIGHT).copy()
    else:
        size = (int(rng.integers(1, 30)), int(rng.integers(1, 30)), 3) if kind == 'small' \
            else (60, 80, 3)
        pixels = rng.integers(0, 256, size, dtype=np.uint8)
    encoding = draw(st.sampled_from(['rgb8'] * 3 + ['bgr8'] * 2 + ['mono8']))
    if encoding == 'mono8':
        pixels = pixels[..., 0].copy()
    pad = draw(st.integers(0, 3))
    rows = pixels.reshape(pixels.shape[0], -1)
    rows = np.hstack([rows, np.zeros((rows.shape[0], pad), dtype=np.uint8)])
    message.encoding = encoding
    message.height, message.width = pixels.shape[0], pixels.shape[1]
    message.step = rows.shape[1]
    message.data = rows.tobytes()
    mutation = draw(st.sampled_from(['none'] * 12 + ['step', 'height', 'width', 'cut']))
    if mutation == 'step':
        message.step = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'height':
        message.height = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'width':
        message.width = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'cut':
        message.data = bytes(message.data)[:draw(st.integers(0, len(message.data)))]
    return message


def check_tracker(node):
    for side in ('left', 'right'):
        assert len(node.buffers[side]) <= node.params.pair_buffer
    values = {kv.key: kv.value for kv in node.diagnostics().values}
    assert int(values['pairs_processed']) == node.pairs


def feed_image(node, side, message, partner):
    node._on_image(side, message)
    if partner:  # the other camera's image of the same stamp, to reach the tracking
        copy = Image()
        copy.header, copy.encoding, copy.height, copy.width, copy.step, copy.data = (
            message.header, message.encoding, message.height, message.width, message.step,
            message.data)
        if partner == 'resized' and copy.height > 1:  # a pair of two sizes
            copy.height -= 1
            copy.data = bytes(copy.data)[:copy.height * copy.step]
        node._on_image('right' if side == 'left' else 'left', copy)
    check_tracker(node)


#: The other camera's image of the same stamp: mostly, sometimes none or of another size.
partners = st.sampled_from([True] * 8 + [False, 'resized'])


@fuzz('images')
@given(message=images(), side=st.sampled_from(['left', 'right']), partner=partners)
def test_tracker_images(trackers, message, side, partner):
    seen['images'] += 1
    reach['images'].generated()
    before = refusals(trackers[0])
    feed_image(trackers[0], side, message, partner)
    if refusals(trackers[0]) == before:
        reach['images'].reached()


@fuzz('ssd_images')
@given(message=images(), side=st.sampled_from(['left', 'right']), partner=partners)
def test_ssd_tracker_images(trackers, message, side, partner):
    seen['ssd_images'] += 1
    reach['ssd_images'].generated()
    before = refusals(trackers[1])
    feed_image(trackers[1], side, message, partner)
    if refusals(trackers[1]) == before:
        reach['ssd_images'].reached()


# -- feature tables --------------------------------------------------------------------------

#: A table's coordinates: in the images mostly, else plausible or wild.
coordinates = mostly(st.just(st.floats(0.0, 479.0)),
                     st.just(st.one_of(st.floats(-1.0, 700.0), floats)))


MUTATIONS = ['none'] * 40 + ['drop', 'duplicate', 'type', 'offset', 'count', 'step',
                             'height', 'width', 'data', 'endian', 'ids', 'same_id']


@st.composite
def tables(draw, ids=st.integers(0, 2 ** 32 - 1), values=coordinates):
    """Return a STEREO_FEATURES table of wild values, then maybe with a broken layout."""
    n = draw(st.integers(0, 8))
    values = draw(values)
    features = {draw(ids): [draw(values) for _ in range(4)] for _ in range(n)}
    message = features_message(features, stamp_from_nanoseconds(draw(stamps)))
    mutation = draw(st.sampled_from(MUTATIONS))
    if mutation == 'drop' and message.fields:
        del message.fields[draw(st.integers(0, len(message.fields) - 1))]
    elif mutation == 'duplicate':
        message.fields = list(message.fields) + [message.fields[1]]
    elif mutation == 'type':
        message.fields[draw(st.integers(0, 4))].datatype = draw(st.integers(0, 255))
    elif mutation == 'offset':
        message.fields[draw(st.integers(0, 4))].offset = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'count':
        message.fields[draw(st.integers(0, 4))].count = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'step':
        message.point_step = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'height':
        message.height = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'width':
        message.width = draw(st.integers(0, 2 ** 32 - 1))
    elif mutation == 'data':
        message.data = draw(st.binary(max_size=200))
    elif mutation == 'endian':
        message.is_bigendian = True
    elif mutation == 'same_id' and n > 1:  # the first row's id in the second row
        data = bytearray(message.data)
        data[message.point_step:message.point_step + 4] = data[:4]
        message.data = bytes(data)
    elif mutation == 'ids':  # a field named like ours with a foreign datatype
        message.fields = [PointField(name='id', offset=0, datatype=PointField.FLOAT64,
                                     count=1)] + list(message.fields[1:])
    return message


@fuzz('init')
@given(message=tables(), targets=st.lists(st.integers(0, 5), max_size=6, unique=True),
       good=st.sampled_from([True] * 4 + [False]))
def test_ssd_tracker_init(trackers, message, targets, good):
    seen['init'] += 1
    reach['init'].generated()
    node = trackers[1]
    before = refusals(node)
    if good:  # points of the discs scene: the templates are cut, then tracked
        message = features_message({i: np.r_[CENTRES[i], CENTRES[i] - [12.0, 0.0]]
                                    for i in targets})
    node._on_init(message)
    if node._pending_init is not None:  # taken on the next pair
        feed_image(node, 'left', pair_image(node), True)
    check_tracker(node)
    if refusals(node) == before:
        reach['init'].reached()


def pair_image(node):
    """Return a left scene image stamped after every image the tracker has seen."""
    newest = max([node.last_pair or 0] + list(node.time.newest.values())) + 1_000_000
    message = Image()
    message.header.stamp = stamp_from_nanoseconds(newest)
    message.encoding, message.height, message.width = 'rgb8', LEFT.shape[0], LEFT.shape[1]
    message.step, message.data = LEFT.shape[1] * 3, LEFT.tobytes()
    return message


def fingerprint(learner):
    stats = learner.stats
    return (stats.rank1_updates, stats.bootstrap_samples, learner.tile_learner.tick,
            int((learner.store.keys >= 0).sum()))


def check_learner(node, frames, before):
    node.learning.wait()  # the frame handed to the learning thread, learned
    assert len(node.waiting) <= node.params.waiting_frames
    assert len(node.poses.poses) <= node.params.pose_buffer
    assert len(node.learner.queue) <= node.learner.config.queue_length
    if node.counts['frames'] == frames:
        assert fingerprint(node.learner) == before, 'the model changed without a frame'
    values = {kv.key: kv.value for kv in node.diagnostics().values}
    assert int(values['frames_learned']) == node.counts['frames']


def refused_table(kind):
    """Return a STEREO_FEATURES table that the learner refuses as ``features_<kind>``.

    The fuzz below draws each of these too, but some rarely (a repeated id: a
    few in a thousand tables); these examples make every kind the last test
    asserts run whatever the generator's sequence.
    """
    state = [100.0, 120.0, 90.0, 120.0]
    if kind == 'empty':
        return features_message({})
    if kind == 'non_finite':
        return features_message({1: [np.nan, 120.0, 90.0, 120.0]})
    if kind == 'outside_image':
        return features_message({1: [100.0, 5000.0, 90.0, 120.0]})
    message = features_message({1: state, 2: state})
    if kind == 'layout':
        message.point_step += 1
    else:  # duplicate_ids: the first row's id in the second row
        data = bytearray(message.data)
        data[message.point_step:message.point_step + 4] = data[:4]
        message.data = bytes(data)
    return message


@fuzz('features')
@given(message=tables(), which=st.integers(0, 1))
@example(message=refused_table('duplicate_ids'), which=0)
@example(message=refused_table('layout'), which=1)
@example(message=refused_table('non_finite'), which=0)
@example(message=refused_table('outside_image'), which=1)
@example(message=refused_table('empty'), which=0)
def test_learner_features(learners, message, which):
    seen['features'] += 1
    reach['features'].generated()
    node = learners[which]
    frames, before = node.counts['frames'], fingerprint(node.learner)
    refused = refusals(node)
    node._on_features(message)
    check_learner(node, frames, before)
    if refusals(node) == refused:
        reach['features'].reached()


# -- hand poses ------------------------------------------------------------------------------

names = mostly(st.just(list(WAM_DH.names)), st.one_of(st.lists(st.sampled_from(
    list(WAM_DH.names) + ['gripper', '']), max_size=9), st.lists(texts, max_size=3)))
positions = mostly(st.tuples(*(st.floats(lo, hi) for lo, hi in zip(
    WAM_DH.lower, WAM_DH.upper))).map(list), st.one_of(
        st.lists(st.floats(-3.5, 3.5), min_size=7, max_size=7), st.lists(floats, max_size=9)))


@fuzz('joints')
@given(joint_names=names, values=positions, stamp=stamps)
def test_learner_joint_states(learners, joint_names, values, stamp):
    seen['joints'] += 1
    reach['joints'].generated()
    node = learners[0]
    refused = refusals(node)
    message = JointState()
    message.header.stamp = stamp_from_nanoseconds(stamp)
    message.name, message.position = joint_names, values
    frames, before = node.counts['frames'], fingerprint(node.learner)
    node.poses._on_joints(message)
    check_learner(node, frames, before)
    if refusals(node) == refused:
        reach['joints'].reached()


@fuzz('poses')
@given(values=mostly(
    st.lists(st.floats(-2.0, 2.0), min_size=7, max_size=7).filter(
        lambda v: np.linalg.norm(v[3:]) > 1e-3),
    st.lists(st.one_of(st.floats(-2.0, 2.0), floats), min_size=7, max_size=7)),
       unit=st.sampled_from([True] * 9 + [False]),
       frame=st.sampled_from(['base_link'] * 8 + ['world', '']), stamp=stamps)
def test_learner_poses(learners, values, unit, frame, stamp):
    seen['poses'] += 1
    reach['poses'].generated()
    node = learners[1]
    refused = refusals(node)
    message = PoseStamped()
    message.header.stamp = stamp_from_nanoseconds(stamp)
    message.header.frame_id = frame
    q = np.array(values[3:])
    if unit and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6:
        q = q / np.linalg.norm(q)
    p, o = message.pose.position, message.pose.orientation
    p.x, p.y, p.z = values[:3]
    o.x, o.y, o.z, o.w = (float(v) for v in q)
    frames, before = node.counts['frames'], fingerprint(node.learner)
    node.poses._on_pose(message)
    check_learner(node, frames, before)
    if refusals(node) == refused:
        reach['poses'].reached()


# -- paired frames: the learning path itself -------------------------------------------------

RIG = synthetic.SyntheticRig()
TARGETS = synthetic.scene_targets(np.random.default_rng(4), forward_kinematics(WAM_READY), RIG,
                                  n=4)
clock = {'stamp': 5 * 10 ** 18}


@fuzz('frames')
@given(offsets=st.lists(st.floats(-0.15, 0.15), min_size=7, max_size=7),
       noise=st.one_of(st.just(0.0), st.floats(0.0, 50.0)), drop=st.integers(0, 4),
       gap=st.integers(0, 20_000_000))
def test_learner_paired_frames(learners, offsets, noise, drop, gap):
    """Frames of the synthetic rig, poses at the same stamps; noise, missing targets."""
    seen['frames'] += 1
    reach['frames'].generated()
    node = learners[0]
    clock['stamp'] += 1_000_000 + gap
    q = np.clip(np.array(WAM_READY) + offsets, WAM_DH.lower, WAM_DH.upper)
    features = RIG.observe(forward_kinematics(q), TARGETS)
    rng = np.random.default_rng(int(noise * 1000) + drop)
    features = {i: np.asarray(v) + rng.normal(0.0, noise, 4)
                for i, v in features.items() if i != drop}
    stamp = stamp_from_nanoseconds(clock['stamp'])
    joints = JointState(name=list(WAM_DH.names), position=[float(v) for v in q])
    joints.header.stamp = stamp
    frames, before = node.counts['frames'], fingerprint(node.learner)
    node.poses._on_joints(joints)
    node._on_features(features_message({i: np.clip(v, 0.0, 639.0) for i, v in
                                        features.items()}, stamp))
    check_learner(node, frames, before)
    if node.counts['frames'] > frames:
        reach['frames'].reached()


def test_every_fuzz_test_ran_its_examples_and_reached_the_deep_paths(trackers, learners):
    """The examples of the tests above (those run in this session) reached their budget.

    And they got past the checks: pairs tracked, frames learned from, refusals of each kind.
    """
    ran = {name: count for name, count in seen.items() if count}
    for name, count in ran.items():
        assert count >= 0.9 * EXAMPLES[name], (name, count)
    tracker, ssd = trackers
    learner, pose_learner = learners
    print('fuzzed node inputs: %s, %d in all; pairs tracked %d (ssd %d); frames learned %d '
          '(pose source %d), %d rank-1 updates, %d bootstrap samples; refusals: %s %s'
          % (ran, sum(ran.values()), tracker.pairs, ssd.pairs, learner.counts['frames'],
             pose_learner.counts['frames'], learner.learner.stats.rank1_updates,
             learner.learner.stats.bootstrap_samples, tracker.log.counts, learner.log.counts))
    print('ssd refusals: %s' % ssd.log.counts)
    check_all(reach.values())
    if 'images' in ran:
        assert tracker.pairs >= 50
    if 'init' in ran:
        assert ssd.pairs >= 50
        assert all(tracker.log.counts.get('images_' + k) for k in (
            'encoding', 'step', 'data_size', 'empty', 'size_mismatch', 'out_of_order',
            'unpaired'))
    if 'frames' in ran:
        assert learner.counts['frames'] >= 0.5 * EXAMPLES['frames']
        assert learner.learner.stats.bootstrap_samples > 0
    if 'features' in ran:
        assert all(learner.log.counts.get('features_' + k) for k in (
            'layout', 'non_finite', 'outside_image', 'duplicate_ids', 'empty'))
