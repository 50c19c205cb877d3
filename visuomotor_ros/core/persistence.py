"""The learner's files (checkpoints): their format, its checks, the atomic write.

A learner file is an uncompressed ``.npz`` of plain arrays (never a pickle,
nor any Python object), format :data:`FORMAT_VERSION`:

- ``format_version`` (int), ``config`` (the ``LearnerConfig`` as sorted JSON),
  ``tick`` (frames observed), ``stats`` (the ``LearnerStats`` as JSON; files
  of older versions lack it);
- the tiles held: ``held`` (slots, h), ``keys`` (h), ``last_used`` (h); per
  camera c, ``cam<c>_theta`` (h, 36), ``cam<c>_sigma`` (h, 36, 36),
  ``cam<c>_active`` (h), ``cam<c>_updates`` (h), ``cam<c>_noise`` (h) (NaN
  allowed where not active), and the bootstrap buffers ``cam<c>_boot_slots``
  (b), ``cam<c>_boot_counts`` (b), ``cam<c>_boot_data`` (b, size, 16);
- the queue: ``queue_poses`` (q, 4, 4), ``queue_sizes`` (q), ``queue_ids``
  and ``queue_states`` (sum of sizes, 4), the frames' targets one after the other;
- ``rig_<name>``: ``RigModel.get_state()`` (modes hybrid and rig),
  ``field_<name>``: ``ImageResidual.state()`` (hybrid).

:func:`load` checks everything before it changes anything: the archive's
checksums, the version, the configuration (it must equal the loading
learner's), every array's type, shape, range and finiteness; a bad file
raises ``ValueError`` and leaves the learner as it was.
"""

from dataclasses import asdict
import json
import os
import tempfile
import zipfile

import numpy as np

from visuomotor_ros.core.bootstrap import BootstrapEntry, SAMPLE_WIDTH
from visuomotor_ros.core.geometry import check_transform
from visuomotor_ros.core.pairing import QueuedFrame
from visuomotor_ros.core.tile_learner import LearnerStats

#: 2: the rig model (modes hybrid and rig).
FORMAT_VERSION = 2
_ESTIMATOR_ARRAYS = ('theta', 'sigma', 'active', 'updates', 'noise')


def save(learner, path):
    """Write ``learner`` (a ``VisuomotorLearner``) to ``path`` atomically (:func:`write_atomic`).

    Pending updates are written as they are: the learner flushes them first.
    """
    write_atomic(path, learner_arrays(learner))


def learner_arrays(learner):
    """Return the arrays of the file of ``learner``: ``{name: array}`` (see the module)."""
    tiles = learner.tile_learner
    held = np.flatnonzero(tiles.store.keys >= 0)
    arrays = {
        'format_version': np.array(FORMAT_VERSION),
        'config': np.array(json.dumps(asdict(learner.config), sort_keys=True)),
        'tick': np.array(tiles.tick),
        'stats': np.array(json.dumps(asdict(tiles.stats), sort_keys=True)),
        'held': held,
        'keys': tiles.store.keys[held],
        'last_used': tiles.store.last_used[held],
    }
    for c, bank in enumerate(tiles.banks):
        for name, value in bank.state(held).items():
            arrays['cam%d_%s' % (c, name)] = value
        boot = tiles.buffers[c].items()
        arrays['cam%d_boot_slots' % c] = np.array([s for s, _ in boot], dtype=np.int64)
        arrays['cam%d_boot_counts' % c] = np.array([e.count for _, e in boot], dtype=np.int64)
        arrays['cam%d_boot_data' % c] = (
            np.stack([e.samples for _, e in boot]) if boot
            else np.zeros((0, learner.config.bootstrap_max_samples, SAMPLE_WIDTH)))
    if learner.rig is not None:
        for name, value in learner.rig.get_state().items():
            arrays['rig_' + name] = np.asarray(value)
    if learner.field is not None:
        for name, value in learner.field.state().items():
            arrays['field_' + name] = value
    queue = tiles.visited.frames
    arrays['queue_poses'] = np.array([f.pose for f in queue]).reshape(-1, 4, 4)
    arrays['queue_sizes'] = np.array([len(f.ids) for f in queue], dtype=np.int64)
    arrays['queue_ids'] = (np.concatenate([f.ids for f in queue])
                           if queue else np.zeros(0, dtype=np.int64))
    arrays['queue_states'] = (np.concatenate([f.states for f in queue])
                              if queue else np.zeros((0, 4)))
    return arrays


def write_atomic(path, arrays):
    """Write ``arrays`` as an ``.npz`` to ``path`` atomically: temporary file, then rename.

    The temporary file ``.<name>.<random>.tmp`` sits next to ``path``; the data
    and the folder are synced, so a write killed at any moment leaves the
    previous file intact (and at most that temporary file behind).
    """
    folder = os.path.dirname(os.path.abspath(path))
    handle, tmp = tempfile.mkstemp(prefix='.%s.' % os.path.basename(path), suffix='.tmp',
                                   dir=folder)
    try:
        with os.fdopen(handle, 'wb') as stream:
            np.savez(stream, **arrays)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        directory = os.open(folder, os.O_RDONLY)
    except OSError:
        return  # e.g. a platform without directory handles: the rename is done
    try:
        os.fsync(directory)
    except OSError:
        pass
    finally:
        os.close(directory)


def load(learner, path):
    """Replace the state of ``learner`` (a ``VisuomotorLearner``) with the one saved at ``path``.

    Raises
    ------
    FileNotFoundError
        If there is no file.
    ValueError
        If the file is not a learner file, is truncated or corrupted, of
        another format version, or was saved with another configuration; the
        learner is unchanged then.
    """
    arrays = read_arrays(path)
    check_header(arrays, learner.config, path)
    try:
        check_tiles(arrays, learner.config)
        check_queue(arrays, learner.config)
    except ValueError as error:
        raise ValueError('learner file %s is corrupted: %s' % (path, error)) from None
    learner.__dict__.update(restored(type(learner)(learner.config), arrays, path).__dict__)


def read_arrays(path):
    """Return the arrays of the ``.npz`` at ``path``, every member's checksum checked.

    Raises ``ValueError`` for anything but a readable archive of plain arrays
    (``FileNotFoundError`` if there is no file).
    """
    try:
        with zipfile.ZipFile(path) as archive:
            # np.load reads no further than an array's data, so a member's
            # checksum might never be checked: check every member first.
            broken = archive.testzip()
        if broken is not None:
            raise ValueError('checksum of %s does not match (corrupted)' % broken)
        with np.load(path, allow_pickle=False) as archive:
            return {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise
    except Exception as error:  # zipfile, format, checksum and pickle errors: a bad file
        raise ValueError('cannot read learner file %s: %s' % (path, error)) from None


def check_header(arrays, config, path):
    """Check the file's format version and that it was saved with ``config``."""
    try:
        version = int(arrays['format_version'])
        saved = json.loads(str(arrays['config']))
    except (KeyError, ValueError, TypeError) as error:
        raise ValueError('%s is not a visuomotor learner file (%s)' % (path, error)) from None
    if version != FORMAT_VERSION:
        raise ValueError('learner file %s has format version %d, expected %d'
                         % (path, version, FORMAT_VERSION))
    mine = json.loads(json.dumps(asdict(config), sort_keys=True))
    if not isinstance(saved, dict):
        raise ValueError('learner file %s holds no configuration' % path)
    if saved != mine:
        diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
        raise ValueError('learner file %s was saved with another configuration (differs in: '
                         '%s)' % (path, ', '.join(diff)))


def checked_array(arrays, name, kinds, shape, finite=True):
    """Return array ``name``, checking its dtype kind, ``shape`` (None: free) and finiteness."""
    if name not in arrays:
        raise ValueError('missing array %s' % name)
    value = arrays[name]
    if value.dtype.kind not in kinds or value.ndim != len(shape) or any(
            want is not None and have != want for have, want in zip(value.shape, shape)):
        raise ValueError('array %s is %s %s, expected kind %s, shape %s'
                         % (name, value.dtype, value.shape, kinds, shape))
    if finite and value.dtype.kind == 'f' and not np.all(np.isfinite(value)):
        raise ValueError('array %s contains NaN or Inf' % name)
    return value


def check_tiles(arrays, config):
    """Check the tick, the tiles held, their estimators and bootstrap buffers (``ValueError``)."""
    checked_array(arrays, 'tick', 'iu', ())
    held = checked_array(arrays, 'held', 'iu', (None,))
    n = len(held)
    if np.any(held < 0) or np.any(held >= config.capacity) or len(np.unique(held)) != n:
        raise ValueError('tile slots out of range or repeated')
    if np.any(checked_array(arrays, 'keys', 'iu', (n,)) < 0):
        raise ValueError('negative tile keys')
    checked_array(arrays, 'last_used', 'iu', (n,))
    for cam in range(2):
        active = checked_array(arrays, 'cam%d_active' % cam, 'b', (n,))
        checked_array(arrays, 'cam%d_updates' % cam, 'iu', (n,))
        for name, shape in (('theta', (n, 36)), ('sigma', (n, 36, 36)), ('noise', (n,))):
            # Estimators not bootstrapped yet may hold NaN; the others must be finite.
            value = checked_array(arrays, 'cam%d_%s' % (cam, name), 'f', shape, finite=False)
            if not np.all(np.isfinite(value[active])):
                raise ValueError('array cam%d_%s contains NaN or Inf' % (cam, name))
        check_bootstrap_buffers(arrays, config, cam)


def check_bootstrap_buffers(arrays, config, cam):
    """Check camera ``cam``'s bootstrap buffers: slots, counts and finite samples."""
    slots = checked_array(arrays, 'cam%d_boot_slots' % cam, 'iu', (None,))
    if np.any(slots < 0) or np.any(slots >= config.capacity) \
            or len(np.unique(slots)) != len(slots):
        raise ValueError('bootstrap slots out of range or repeated')
    counts = checked_array(arrays, 'cam%d_boot_counts' % cam, 'iu', (len(slots),))
    data = checked_array(arrays, 'cam%d_boot_data' % cam, 'f',
                         (len(slots), config.bootstrap_max_samples, SAMPLE_WIDTH), finite=False)
    # Rows beyond a tile's sample count are unused (uninitialised) memory.
    if np.any(counts < 0) or not all(np.all(np.isfinite(d[:k])) for d, k in zip(
            data, np.minimum(counts, config.bootstrap_max_samples))):
        raise ValueError('bootstrap samples negative in number or not finite')


def check_queue(arrays, config):
    """Check the queued frames: at most ``queue_length``, rigid poses, targets in number."""
    poses = checked_array(arrays, 'queue_poses', 'f', (None, 4, 4))
    sizes = checked_array(arrays, 'queue_sizes', 'iu', (len(poses),))
    if len(poses) > config.queue_length:
        raise ValueError('queue of %d states, queue_length is %d'
                         % (len(poses), config.queue_length))
    for pose in poses:
        check_transform(pose, 'queued pose')
    checked_array(arrays, 'queue_ids', 'iu', (int(sizes.sum()),))
    checked_array(arrays, 'queue_states', 'f', (int(sizes.sum()), 4))


def restored(fresh, arrays, path):
    """Load checked ``arrays`` into ``fresh`` (a new learner of the file's configuration).

    Returns ``fresh``; raises ``ValueError`` if the rig model, the residual
    field or the tiles refuse their arrays.
    """
    parts = [] if fresh.rig is None else [(fresh.rig.set_state, 'rig_', 'rig model')]
    if fresh.field is not None:
        parts.append((fresh.field.restore, 'field_', 'residual field'))
    for restore, prefix, what in parts:
        try:
            restore({name[len(prefix):]: value for name, value in arrays.items()
                     if name.startswith(prefix)})
        except (KeyError, ValueError, TypeError) as error:
            raise ValueError('learner file %s holds a bad %s: %s' % (path, what, error)) from None
    if fresh.field is not None:
        fresh.field.prepare()       # solved now, not in the first frame's parameters
    try:
        restore_tiles(fresh.tile_learner, arrays)
    except (KeyError, ValueError, IndexError, TypeError, AttributeError) as error:
        raise ValueError('learner file %s is inconsistent: %s' % (path, error)) from None
    return fresh


def restore_tiles(tiles, arrays):
    """Load the tiles, estimators, bootstrap buffers, queue and counters into ``tiles``."""
    held = arrays['held'].astype(np.int64)
    keys = np.full(tiles.store.capacity, -1, dtype=np.int64)
    last_used = np.zeros(tiles.store.capacity, dtype=np.int64)
    keys[held] = arrays['keys']
    last_used[held] = arrays['last_used']
    tiles.store.restore(keys, last_used)
    for c, bank in enumerate(tiles.banks):
        bank.restore(held, *(arrays['cam%d_%s' % (c, name)] for name in _ESTIMATOR_ARRAYS))
        for slot, count, samples in zip(arrays['cam%d_boot_slots' % c].tolist(),
                                        arrays['cam%d_boot_counts' % c].tolist(),
                                        arrays['cam%d_boot_data' % c]):
            tiles.buffers[c][slot] = BootstrapEntry(samples.copy(), count, count)
    tiles.tick = int(arrays['tick'])
    offset = 0
    for pose, size in zip(arrays['queue_poses'], arrays['queue_sizes'].tolist()):
        tiles.visited.frames.append(QueuedFrame(pose, arrays['queue_ids'][offset:offset + size],
                                                arrays['queue_states'][offset:offset + size]))
        offset += size
    if 'stats' in arrays:  # the counters (files of older versions lack them)
        stats = json.loads(str(arrays['stats']))
        tiles.stats = LearnerStats(**{k: int(stats.get(k, 0)) for k in asdict(tiles.stats)})
