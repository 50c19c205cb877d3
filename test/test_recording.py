"""Bags: the MCAP layout (read back with the mcap readers), thinning, and offline learning.

The graph test records a short exploration of the real node processes, reads
the bag back with the ``mcap`` reader (and decodes it with ``mcap_ros2``, the
decoder Foxglove's tools share, from the definitions stored in the file),
checks topics, counts and stamps, then learns offline from it and compares
the checkpoint with the one the learner node saved: the same frames in, the
same parameters out.
"""

from dataclasses import replace
import os

from builtin_interfaces.msg import Time
from hypothesis import given, settings, strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image
import yaml

from visuomotor_ros.conversions import image_from_array
from visuomotor_ros.core.learner import VisuomotorLearner
from visuomotor_ros.interfaces import features_message
from visuomotor_ros.nodes.learner import learner_config
from visuomotor_ros.learn_from_bag import (checkpoint_difference, frames_from_bag, learn,
                                           learner_params_from_file, main, node_parameters)
from visuomotor_ros.recording import (bag_topics, BagWriter, header_stamp_ns, keep_thinned,
                                      message_definition, read_bag, read_messages)

EXPLORE_SECONDS = 40.0
THIN_PERIOD = 0.5
#: The learner's mode in the recorded run: the rig model, its residual field and the tiles
#: all learn, and all of them are in the checkpoint compared.
MODE = 'hybrid'
TIMEOUT = 240.0


def _decoded(path):
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        messages = [(channel.topic, schema, channel, decoded) for schema, channel, _, decoded
                    in reader.iter_decoded_messages(log_time_order=False)]
    return header, messages


def test_a_bag_holds_cdr_messages_with_ros2msg_schemas_the_mcap_decoder_reads(tmp_path):
    path = str(tmp_path / 'bag.mcap')
    writer = BagWriter(path)
    stamp = Time(sec=12, nanosec=345)
    features = features_message({3: (1.5, 2.5, 3.5, 4.5), 7: (10.0, 20.0, 30.0, 40.0)},
                                stamp, 'left_camera_optical')
    image = image_from_array(np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3), 'rgb8',
                             stamp, 'left_camera_optical')
    writer.write('/features', 'sensor_msgs/msg/PointCloud2', serialize_message(features), 5)
    writer.write('/stereo/left/image_raw', 'sensor_msgs/msg/Image', serialize_message(image), 6)
    writer.write('/features', 'sensor_msgs/msg/PointCloud2', serialize_message(features), 7)
    writer.close()
    header, messages = _decoded(path)
    assert header.profile == 'ros2'
    assert [m[0] for m in messages] == ['/features', '/stereo/left/image_raw', '/features']
    topic, schema, channel, decoded = messages[1]
    assert (schema.name, schema.encoding, channel.message_encoding) == (
        'sensor_msgs/msg/Image', 'ros2msg', 'cdr')
    assert 'offered_qos_profiles' in channel.metadata
    assert (decoded.header.stamp.sec, decoded.header.stamp.nanosec) == (12, 345)
    assert (decoded.width, decoded.height, decoded.encoding) == (3, 2, 'rgb8')
    assert bytes(decoded.data) == bytes(image.data)
    assert messages[0][3].width == 2 and bytes(messages[0][3].data) == bytes(features.data)
    assert bag_topics(path) == {'/features': ('sensor_msgs/msg/PointCloud2', 2),
                                '/stereo/left/image_raw': ('sensor_msgs/msg/Image', 1)}
    (topic, message, log_time), = list(read_messages(path, ['/stereo/left/image_raw']))
    assert isinstance(message, Image) and log_time == 6 and message.data == image.data


def test_a_message_definition_lists_each_type_it_uses_once_after_the_delimiter():
    text = message_definition('visualization_msgs/msg/MarkerArray')
    assert text.startswith('Marker[] markers\n')
    names = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
    assert len(names) == len(set(names))
    for name in ('visualization_msgs/msg/Marker', 'std_msgs/msg/Header',
                 'builtin_interfaces/msg/Time', 'geometry_msgs/msg/Point'):
        assert name in names
    assert text.count('=' * 80 + '\nMSG: ') == len(names)
    with pytest.raises(ValueError, match='not a message type'):
        message_definition('sensor_msgs/srv/Nothing/else')


def test_the_header_stamp_is_read_from_the_serialized_message():
    image = Image()
    image.header.stamp = Time(sec=1234, nanosec=987654321)
    assert header_stamp_ns(serialize_message(image)) == 1234 * 10 ** 9 + 987654321
    with pytest.raises(ValueError, match='no header stamp'):
        header_stamp_ns(b'\x00\x01\x00\x00')


@settings(max_examples=200, deadline=None, derandomize=True)
@given(st.lists(st.integers(0, 10 ** 10), min_size=1, max_size=60),
       st.integers(1, 10 ** 9))
def test_thinning_keeps_one_frame_per_period_slot(stamps, period):
    stamps = sorted(stamps)
    kept, last = [], None
    for stamp in stamps:
        if keep_thinned(stamp, last, period):
            kept.append(stamp)
            last = stamp
    slots = [s // period for s in stamps]
    # One kept frame per occupied slot: the first of that slot.
    assert [k // period for k in kept] == sorted(set(slots))
    assert all(k == min(s for s in stamps if s // period == k // period) for k in kept)


def test_the_learner_section_of_a_parameter_file_configures_the_offline_learner(tmp_path):
    path = tmp_path / 'params.yaml'
    path.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n    budget: 7\n'
                    '/**/learner:\n  ros__parameters:\n    tilings: 4\n'
                    '    tile_widths: [64.0, 64.0, 64.0, 64.0]\n'
                    'servo:\n  ros__parameters:\n    tilings: 9\n')
    assert node_parameters(str(path), 'learner') == {
        'use_sim_time': True, 'budget': 7, 'tilings': 4, 'tile_widths': [64.0] * 4}
    params = learner_params_from_file(str(path))
    assert (params.tilings, params.budget, params.tile_widths) == (4, 7, (64.0,) * 4)


@pytest.fixture
def recorded_run(tmp_path):
    """Record a short exploration; return (bag path, online checkpoint, learner frames)."""
    from visuomotor_ros.graph_demo import (explore, Graph, Observer, start_recorded_graph,
                                           start_recording, stop_recording)
    graph = Graph(str(tmp_path))
    observer = Observer('recording_test')
    bag = str(tmp_path / 'run.mcap')
    online = str(tmp_path / 'online.npz')
    recorder = None
    try:
        recorder = start_recording(observer, bag, THIN_PERIOD)
        # The 15 Hz camera this test's thinning and loss bounds are measured at.
        start_recorded_graph(graph, observer, recorder,
                             bridge={'camera_rate': 15.0, 'real_time_factor': 1.0},
                             learner={'checkpoint_path': online, 'checkpoint_period': 0.0,
                                      'mode': MODE})
        explore(observer, EXPLORE_SECONDS, TIMEOUT)
        frames = stop_recording(observer, graph, recorder, 60.0)
        print('\njoint states the recorder lost and its spare filled in: %s' % recorder.filled)
        recorder = None
    finally:
        if recorder is not None:
            recorder.close()
        observer.close()
        codes = graph.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    return bag, online, frames


def test_a_recorded_run_reads_back_and_learns_offline_to_the_online_model(recorded_run,
                                                                          tmp_path):
    bag, online, learned_online = recorded_run
    topics = bag_topics(bag)
    print('\nbag %s (%.1f MB): %s' % (bag, os.path.getsize(bag) / 1e6, {
        t: c for t, (_, c) in sorted(topics.items())}))
    for topic in ('/clock', '/joint_states', '/ee_pose', '/stereo/left/image_raw',
                  '/stereo/right/image_raw', '/stereo/left/camera_info', '/features',
                  '/visuomotor/parameters', '/features/predicted', '/goal_pose',
                  '/motion_status', '/servo/status', '/diagnostics'):
        assert topic in topics, topic
    assert topics['/visuomotor/parameters'][1] == learned_online > 20
    stamped = ('/features', '/joint_states', '/visuomotor/parameters',
               '/stereo/left/image_raw', '/stereo/right/image_raw')
    stamps = {topic: [] for topic in stamped}
    for topic, _, log_time, data in read_bag(bag, stamped, log_time_order=True):
        stamps[topic].append((header_stamp_ns(data), log_time))
    for topic in stamped:
        header = [s for s, _ in stamps[topic]]
        assert len(set(header)) == len(header), 'a message twice on %s' % topic
        if topic != '/joint_states':   # (its fill-ins have the spare's log times)
            # In log-time order (the recorder's simulated clock, as ros2 bag play reads a
            # bag) the header stamps strictly increase.
            assert all(b > a for a, b in zip(header, header[1:])), topic
    joints = {s for s, _ in stamps['/joint_states']}
    # Every frame the learner learned has its joint state in the bag (what the offline
    # learner needs, below); of the other features, a loaded host may lose a few joint
    # states to both of the recorder's participants (seen: 1 of 581; allowed: 2 %).
    assert {s for s, _ in stamps['/visuomotor/parameters']} <= joints
    features = {s for s, _ in stamps['/features']}
    assert len(features - joints) <= 0.02 * len(features), sorted(features - joints)
    left = [s for s, _ in stamps['/stereo/left/image_raw']]
    right = [s for s, _ in stamps['/stereo/right/image_raw']]
    period = int(THIN_PERIOD * 1e9)
    kept = sorted(set(left) | set(right))
    assert len({s // period for s in kept}) == len(kept) > 10
    # A pair is kept whole; an image lost on the way (a reliable publisher of depth 2
    # overwrites what a busy reader has not taken) leaves its partner alone.
    print('stereo pairs kept %d; left only %d, right only %d' % (
        len(kept), len(set(left) - set(right)), len(set(right) - set(left))))
    assert len(set(left) ^ set(right)) <= max(2, len(kept) // 10)
    # Thinned to one image per 0.5 s of the 15 Hz camera.
    assert topics['/joint_states'][1] > 5 * len(left)
    config = os.path.join(os.path.dirname(__file__), '..', 'config', 'visuomotor.yaml')
    params = replace(learner_params_from_file(config), mode=MODE)
    frames, source, unpaired = frames_from_bag(bag, params)
    assert (source, unpaired, len(frames)) == ('learned', 0, learned_online)
    learner = learn(frames, params)
    offline = str(tmp_path / 'offline.npz')
    learner.save(offline)
    with np.load(online) as saved:
        rig_arrays = [name for name in saved.files if name.startswith('rig_')]
    assert rig_arrays, 'the checkpoint holds the rig model'
    largest = checkpoint_difference(online, offline)
    print('largest difference between the online and offline learner files: %.3g' % largest)
    status = learner.rig.status()
    print('%d frames; rig model observable %s (%s), %d keyframes, reprojection %.3f px' % (
        len(frames), status.observable, status.reason, status.frames,
        status.reprojection_rms_px))
    assert status.observable   # what is compared is a learned model
    assert largest <= 1e-9
    # The command does the same and writes a file the learner node loads.
    command = str(tmp_path / 'command.npz')
    overrides = tmp_path / 'mode.yaml'
    with open(config) as stream:
        document = yaml.safe_load(stream)
    document['/**/learner']['ros__parameters']['mode'] = MODE
    overrides.write_text(yaml.safe_dump(document))
    assert main([bag, '-o', command, '--params-file', str(overrides)]) == 0
    assert checkpoint_difference(online, command) <= 1e-9
    node_learner = VisuomotorLearner(learner_config(params))
    node_learner.load(command)
    assert node_learner.stats.frames == learned_online


class _CallLog:
    def __init__(self):
        self.calls = []

    def observe(self, features, pose):
        self.calls.append(('observe', sorted(features)))

    def clear_queue(self):
        self.calls.append(('clear_queue',))


def test_a_bag_without_the_learner_is_learned_from_its_features_and_joint_states(tmp_path):
    from builtin_interfaces.msg import Time as Stamp
    from visuomotor_ros.conversions import joint_state_from_positions, stamp_from_nanoseconds
    from visuomotor_ros.core.kinematics import forward_kinematics, WAM_DH, WAM_READY
    path = str(tmp_path / 'robot.mcap')
    writer = BagWriter(path)
    q = np.asarray(WAM_READY, dtype=float)
    stamps = [10 ** 9 * k for k in (1, 2, 3, 4)]
    for k, stamp in enumerate(stamps):
        ros_stamp = stamp_from_nanoseconds(stamp)
        if k != 2:   # the third frame has no joint state: it is not learned
            writer.write('/joint_states', 'sensor_msgs/msg/JointState', serialize_message(
                joint_state_from_positions(WAM_DH.names, q + 0.01 * k, stamp=ros_stamp)), stamp)
        features = features_message({0: (100.0 + k, 100.0, 90.0 + k, 100.0)}, ros_stamp,
                                    'left_camera_optical')
        writer.write('/features', 'sensor_msgs/msg/PointCloud2', serialize_message(features),
                     stamp + 1)
    # A malformed table is skipped, as the node refuses it.
    writer.write('/features', 'sensor_msgs/msg/PointCloud2',
                 serialize_message(features_message({}, Stamp(sec=9))), 9 * 10 ** 9)
    writer.close()
    params = learner_params_from_file(None)
    frames, source, unpaired = frames_from_bag(path, params)
    assert (source, unpaired) == ('features', 1)
    assert [f[0] for f in frames] == [stamps[0], stamps[1], stamps[3]]
    np.testing.assert_allclose(frames[2][2], forward_kinematics(q + 0.03, WAM_DH), atol=0)
    with pytest.raises(ValueError, match='source must be one of'):
        frames_from_bag(path, params, 'everything')
    # Stamps going back (the simulation restarted) clear the queue, as the node does.
    log = _CallLog()
    learn([frames[1], frames[0], frames[2]], params, learner=log)
    assert log.calls == [('observe', [0]), ('clear_queue',), ('observe', [0]),
                         ('observe', [0])]
