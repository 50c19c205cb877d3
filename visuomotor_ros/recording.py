"""Recording and reading ROS 2 bags: MCAP files as rosbag2 writes them (no ROS install needed).

A bag is one ``.mcap`` file with the ``ros2`` profile: every topic a channel
with ``cdr`` message encoding, every type a schema with ``ros2msg`` encoding
holding the complete message definition (the type's ``.msg`` text followed by
each type it uses, after a line of 80 ``=`` and ``MSG: pkg/msg/Type``), so
Foxglove, ``ros2 bag info|play`` (storage mcap) and any MCAP reader open it.
Messages are stored exactly as they travelled (serialized CDR): recording
decodes nothing, except the header stamp of the messages it thins.

* :func:`message_definition`: the ``ros2msg`` text of a type, from its ``.msg`` files;
* :class:`BagWriter`: writes serialized messages to an MCAP file;
* :class:`Recorder`: subscribes (raw) to every topic of the graph, as
  ``ros2 bag record --all`` does, and writes them, image topics thinned;
* :class:`BagRecording`: two recorders (images / the rest) in contexts and
  threads of their own, one bag: what the demo and the tests record with;
* :func:`read_bag` / :func:`read_messages` / :func:`bag_topics`: read a bag back
  (the serialized data, or deserialized rclpy messages).
"""

from collections import deque
import importlib
import os
import struct
import sys
import threading

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

#: Types of the .msg format that are not messages.
PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string', 'wstring'))
#: The line before each dependency in a ``ros2msg`` definition (then ``MSG: pkg/msg/Type``).
DELIMITER = '=' * 80
#: Types thinned by the recorder by default (the heavy ones).
THINNED_TYPES = ('sensor_msgs/msg/Image',)


def _msg_file(type_name):
    """Return the path of the ``.msg`` file of ``pkg/msg/Type`` (ament index, then prefixes)."""
    package, _, name = type_name.split('/')
    folders = []
    try:
        from ament_index_python.packages import get_package_share_directory
        folders.append(get_package_share_directory(package))
    except (ImportError, LookupError, KeyError, ValueError, OSError):
        pass
    folders.append(os.path.join(sys.prefix, 'share', package))
    try:
        module = importlib.import_module(package)
        # <prefix>/lib/pythonX.Y/site-packages/<package> -> <prefix>/share/<package>
        root = os.path.dirname(os.path.abspath(module.__path__[0]))
        folders.append(os.path.join(root, '..', '..', '..', 'share', package))
    except ImportError:
        pass
    for folder in folders:
        path = os.path.join(folder, 'msg', name + '.msg')
        if os.path.isfile(path):
            return path
    raise LookupError('no .msg file of %s (looked in %s)' % (type_name, ', '.join(folders)))


def canonical_type(type_name, package=None):
    """Return ``pkg/msg/Type`` for ``pkg/msg/Type``, ``pkg/Type`` or ``Type`` (in ``package``)."""
    parts = type_name.split('/')
    if len(parts) == 3 and parts[1] == 'msg':
        return type_name
    if len(parts) == 2:
        return '%s/msg/%s' % tuple(parts)
    if len(parts) == 1 and package:
        return '%s/msg/%s' % (package, type_name)
    raise ValueError('%r is not a message type name (pkg/msg/Type)' % type_name)


def field_types(text, package):
    """Return the message types (``pkg/msg/Type``) the fields of a ``.msg`` text use, in order."""
    used = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        token = line.split()[0]
        base = token.split('[', 1)[0].split('<=', 1)[0]
        if base in PRIMITIVES:  # constants are always of a primitive type
            continue
        name = canonical_type(base, package)
        if name not in used:
            used.append(name)
    return used


def message_definition(type_name):
    """Return the complete ``ros2msg`` definition of ``type_name`` (as rosbag2 stores it).

    The type's own ``.msg`` text comes first; each type it uses, directly or
    not, follows once, after the two-line delimiter ``'=' * 80`` and
    ``MSG: pkg/msg/Type``.

    Raises ``LookupError`` when a ``.msg`` file cannot be found.
    """
    type_name = canonical_type(type_name)
    texts, order, todo = {}, [], [type_name]
    while todo:
        name = todo.pop(0)
        if name in texts:
            continue
        with open(_msg_file(name)) as stream:
            texts[name] = stream.read().rstrip('\n')
        order.append(name)
        todo.extend(field_types(texts[name], name.split('/')[0]))
    parts = [texts[type_name]]
    for name in order[1:]:
        parts.append('%s\nMSG: %s\n%s' % (DELIMITER, name, texts[name]))
    return '\n'.join(parts) + '\n'


def message_class(type_name):
    """Return the rclpy message class of ``pkg/msg/Type``."""
    package, _, name = canonical_type(type_name).split('/')
    return getattr(importlib.import_module(package + '.msg'), name)


def type_name_of(message_type):
    """Return ``pkg/msg/Type`` of an rclpy message class."""
    return '%s/msg/%s' % (message_type.__module__.split('.')[0], message_type.__name__)


def header_stamp_ns(data):
    """Return the header stamp (ns) of a serialized message that starts with a Header.

    ``data`` is CDR as rmw sends it: 4 bytes of encapsulation (the second
    byte 1 for little endian), then ``int32 sec, uint32 nanosec``.
    """
    if len(data) < 12:
        raise ValueError('%d bytes hold no header stamp' % len(data))
    order = '<' if data[1] == 1 else '>'
    sec, nanosec = struct.unpack(order + 'iI', bytes(data[4:12]))
    return sec * 1_000_000_000 + nanosec


def keep_thinned(stamp_ns, last_kept_ns, period_ns):
    """Return whether a frame stamped ``stamp_ns`` is kept when thinning to one per period.

    A frame is kept when it falls in a later period slot (``stamp // period``)
    than the last kept one, so frames with the same stamp (the left and right
    images of a stereo pair) are kept or dropped together, and a stamp going
    back (the simulation restarted) starts again. ``period_ns <= 0`` keeps all.
    """
    if period_ns <= 0 or last_kept_ns is None:
        return True
    slot, last = stamp_ns // period_ns, last_kept_ns // period_ns
    return slot != last


class BagWriter:
    """An MCAP file of serialized ROS 2 messages, laid out as rosbag2's MCAP storage writes it.

    Parameters
    ----------
    path : str
        The ``.mcap`` file (its folder is created).
    compression : str
        'zstd' (default, as ``ros2 bag record --storage-preset-profile zstd_fast``), 'lz4' or
        'none'.
    """

    def __init__(self, path, compression='zstd'):
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        self.path = path
        self._stream = open(path, 'wb')
        kind = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}[compression]
        self._writer = Writer(self._stream, compression=kind)
        self._writer.start(profile='ros2', library='visuomotor_ros')
        self._schemas, self._channels, self._sequence = {}, {}, {}
        self.counts = {}
        self.stamps = {}   # topic -> header stamps written, for the topics tracked
        self._lock = threading.Lock()  # recorders on several threads may share a writer

    def track(self, topic):
        """Keep the header stamps written on ``topic`` (a type that starts with a Header)."""
        with self._lock:
            self.stamps.setdefault(topic, set())

    def channel(self, topic, type_name):
        """Return the channel id of ``topic`` (registering it and its schema once)."""
        if topic in self._channels:
            return self._channels[topic]
        type_name = canonical_type(type_name)
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding='ros2msg',
                data=message_definition(type_name).encode())
        # No offered QoS recorded (an empty list): `ros2 bag play` then uses its defaults.
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': '[]'})
        self._sequence[topic] = 0
        self.counts[topic] = 0
        return self._channels[topic]

    def write(self, topic, type_name, data, log_time_ns, publish_time_ns=None):
        """Write one serialized message (bytes) received at ``log_time_ns``."""
        with self._lock:
            channel = self.channel(topic, type_name)
            self._writer.add_message(channel_id=channel, log_time=int(log_time_ns),
                                     data=bytes(data), sequence=self._sequence[topic],
                                     publish_time=int(log_time_ns if publish_time_ns is None
                                                      else publish_time_ns))
            self._sequence[topic] += 1
            self.counts[topic] += 1
            if topic in self.stamps:
                self.stamps[topic].add(header_stamp_ns(data))

    def close(self):
        """Write the summary (index, statistics) and close the file."""
        with self._lock:
            if self._stream.closed:
                return
            self._writer.finish()
            self._stream.close()


class Recorder:
    """Records every topic of the graph to a bag, as ``ros2 bag record --all`` does.

    Every ``discover_period`` seconds (steady clock) it subscribes, with
    serialized (raw) callbacks, to the topics that appeared; each message is
    written with the node clock's time (simulated time under
    ``use_sim_time``) as its log time. The QoS of a subscription follows the
    publishers (reliable if all of them are, transient local if all of them
    are), as rosbag2's adaptive QoS does.

    Messages of ``thinned_types`` (images) are kept once per ``thin_period``
    seconds of their header stamps (see :func:`keep_thinned`), decided per
    stamp for all of those topics at once: the left and right images of one
    stereo pair go together, even when one of them was lost on the way.

    Parameters
    ----------
    node : rclpy.node.Node
    writer : BagWriter or str
        The bag (or the path of a new ``.mcap`` file); several recorders may share one.
    thin_period : float
        Seconds of header stamp between kept images (0: keep every image).
    exclude : sequence of str
        Topics not recorded (e.g. ``/rosout``, ``/parameter_events``).
    thinned_types : sequence of str
    depth : int
        History depth of each subscription.
    discover_period : float
        Seconds (wall) between looks for new topics.
    types : callable, optional
        ``types(type_name) -> bool``: record only the topics of the types it accepts.
    """

    def __init__(self, node, writer, thin_period=0.0, exclude=('/rosout', '/parameter_events'),
                 thinned_types=THINNED_TYPES, depth=500, discover_period=0.5, types=None):
        from rclpy.clock import Clock, ClockType
        self.node = node
        self.writer = BagWriter(writer) if isinstance(writer, str) else writer
        self.types = types
        self.thin_ns = int(round(thin_period * 1e9))
        self.exclude, self.thinned_types = set(exclude), set(thinned_types)
        self.depth = depth
        self.subscriptions = {}
        self.kept = deque(maxlen=16)  # the newest kept stamps of thinned messages
        self.thinned_out = {}
        self.discover()
        self.timer = node.create_timer(discover_period, self.discover,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _qos(self, topic):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        infos = self.node.get_publishers_info_by_topic(topic)
        reliable = infos and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                 for i in infos)
        latched = infos and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                for i in infos)
        return QoSProfile(depth=self.depth,
                          reliability=ReliabilityPolicy.RELIABLE if reliable
                          else ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                          else DurabilityPolicy.VOLATILE)

    def discover(self):
        """Subscribe to the topics (with publishers) not recorded yet."""
        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or topic in self.exclude or len(types) != 1:
                continue
            if self.types is not None and not self.types(types[0]):
                continue
            if not self.node.get_publishers_info_by_topic(topic):
                continue
            try:
                message_type = message_class(types[0])
                message_definition(types[0])
            except (ImportError, AttributeError, LookupError, ValueError) as error:
                self.node.get_logger().warning('not recording %s: %s' % (topic, error))
                self.subscriptions[topic] = None
                continue
            self.subscriptions[topic] = self.node.create_subscription(
                message_type, topic,
                lambda data, topic=topic, name=types[0]: self._on_message(topic, name, data),
                self._qos(topic), raw=True)

    def matched(self, topic):
        """Return whether ``topic`` is subscribed to and matched with a publisher."""
        subscription = self.subscriptions.get(topic)
        return subscription is not None and subscription.get_publisher_count() > 0

    def _on_message(self, topic, type_name, data):
        now = self.node.get_clock().now().nanoseconds
        if self.thin_ns > 0 and type_name in self.thinned_types and not self._keep(data):
            self.thinned_out[topic] = self.thinned_out.get(topic, 0) + 1
            return
        self.writer.write(topic, type_name, data, now)

    def _keep(self, data):
        """Decide by stamp, for all thinned topics at once: both images of a pair go together.

        A stamp is kept if it opens a later period slot than the last kept
        stamp (:func:`keep_thinned`); every message with a kept stamp is
        kept, whichever topic it comes on and in whichever order.
        """
        stamp = header_stamp_ns(data)
        if stamp in self.kept:
            return True
        last = self.kept[-1] if self.kept else None
        if last is not None and stamp < last - self.thin_ns:
            self.kept.clear()  # time went back (the simulation restarted): start again
            last = None
        if not keep_thinned(stamp, last, self.thin_ns) or (last is not None and stamp < last):
            return False
        self.kept.append(stamp)
        return True

    def close(self, finish=True):
        """Stop recording: drop the subscriptions, finish the file; return counts by topic.

        ``finish=False`` leaves the writer open (for the other recorders sharing it).
        """
        self.node.destroy_timer(self.timer)
        for subscription in self.subscriptions.values():
            if subscription is not None:
                self.node.destroy_subscription(subscription)
        self.subscriptions = {}
        if finish:
            self.writer.close()
        return dict(self.writer.counts)


class BagRecording:
    """Records the graph with two :class:`Recorder` s into one bag, each on a thread of its own.

    One records the images, the other every other topic, each in a context
    (a DDS participant: its own sockets and queues) and an executor thread of
    its own. The images then cannot crowd out the small reliable topics: a
    reliable publisher of depth 10 at 15 Hz keeps a message for 0.7 s, less
    than a loaded host may take to repair a sample its reader dropped, and
    the offline learner needs every joint state of the learned frames. The
    log times are each recorder's simulated clock.

    The ``spare`` topics (the joint states) are received a second time, by a
    third participant: a message the recorder lost and the spare received is
    written when the bag closes, with the log time it was received at (its
    stamp if that is later), so that readers in log-time order, as ``ros2 bag
    play`` and Foxglove, place it about where it belongs; ``filled`` counts
    them per topic.

    Parameters
    ----------
    path : str
        The ``.mcap`` file.
    thin_period : float
        Seconds of image stamps between kept stereo pairs.
    spare : mapping
        ``{topic: type name}`` received twice (types that start with a Header).
    """

    def __init__(self, path, thin_period=1.0,
                 spare=(('/joint_states', 'sensor_msgs/msg/JointState'),)):
        from rclpy.qos import QoSProfile
        self.writer = BagWriter(path)
        self.spare_types = dict(spare)
        self.spares = {topic: {} for topic in self.spare_types}
        self.filled = {}
        self.parts = []
        for topic in self.spare_types:
            self.writer.track(topic)
        for name, heavy in (('bag_recorder', False), ('bag_recorder_images', True)):
            context, node = self._start(name)
            self.parts[-1] += (Recorder(node, self.writer, thin_period,
                                        types=lambda t, heavy=heavy:
                                        (t in THINNED_TYPES) == heavy),)
        context, node = self._start('bag_recorder_spare')
        for topic, type_name in self.spare_types.items():
            node.create_subscription(message_class(type_name), topic,
                                     lambda data, topic=topic: self._on_spare(topic, data),
                                     QoSProfile(depth=500), raw=True)
        self.parts[-1] += (None,)
        self.recorder = self.parts[0][-1]

    def _start(self, name):
        """Start a node in a context and an executor thread of its own; return both."""
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter
        context = rclpy.Context()
        rclpy.init(context=context)
        node = rclpy.create_node(name, context=context, parameter_overrides=[
            Parameter('use_sim_time', value=True)])
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        thread = threading.Thread(target=executor.spin, daemon=True)
        thread.start()
        self.parts.append((context, node, executor, thread))
        return context, node

    def _on_spare(self, topic, data):
        node = self.parts[-1][1]
        self.spares[topic][header_stamp_ns(data)] = (bytes(data),
                                                     node.get_clock().now().nanoseconds)
        if len(self.spares[topic]) >= 200:  # forget what the recorder has written
            written = self.writer.stamps[topic]
            for stamp in [s for s in self.spares[topic] if s in written]:
                del self.spares[topic][stamp]

    def close(self):
        """Stop the threads, fill what the recorder lost, finish the bag; return the counts."""
        import rclpy
        for context, node, executor, thread, recorder in self.parts:
            executor.shutdown()
            thread.join(timeout=30.0)
            if recorder is not None:
                recorder.close(finish=False)
            node.destroy_node()
            rclpy.try_shutdown(context=context)
        for topic, received in self.spares.items():
            lost = sorted(s for s in received if s not in self.writer.stamps[topic])
            for stamp in lost:
                data, log_time = received[stamp]
                # (Never before its stamp: the spare's clock starts at 0 until /clock comes.)
                self.writer.write(topic, self.spare_types[topic], data, max(log_time, stamp))
            self.filled[topic] = len(lost)
        self.writer.close()
        return dict(self.writer.counts)


def read_bag(path, topics=None, log_time_order=False):
    """Yield ``(topic, type_name, log_time_ns, data)`` of a bag's messages.

    In file order by default: the order the recorder received them in (per
    topic: the order they were published in, but for messages a
    :class:`BagRecording` filled in at the end); in log-time order with
    ``log_time_order``.
    """
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        for schema, channel, message in reader.iter_messages(topics=topics,
                                                             log_time_order=log_time_order):
            yield channel.topic, schema.name, message.log_time, message.data


def read_messages(path, topics=None):
    """Yield ``(topic, message, log_time_ns)`` with each message deserialized (rclpy)."""
    from rclpy.serialization import deserialize_message
    classes = {}
    for topic, type_name, log_time, data in read_bag(path, topics):
        if type_name not in classes:
            classes[type_name] = message_class(type_name)
        yield topic, deserialize_message(data, classes[type_name]), log_time


def bag_topics(path):
    """Return ``{topic: (type_name, message count)}`` from a bag's summary."""
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    if summary is None:
        raise ValueError('%s has no summary (not closed properly?)' % path)
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    return {channel.topic: (summary.schemas[channel.schema_id].name, counts.get(cid, 0))
            for cid, channel in summary.channels.items()}
