#!/usr/bin/env python3
"""Replay a bag's learner frames into the rig model alone; report when it became observable.

The frames are those ``learn_from_bag`` feeds the learner (the learner's own
frames: its features and the forward kinematics of the joint states), the rig
model configured as the learner node configures it from the parameter file.
Until the rig model is observable the hybrid learner feeds it the raw
features, so up to that frame this is the online model exactly. Deterministic
(the rig model has no random choice; the seed is RigConfig's).

Printed: every change of ``status().reason`` (simulated seconds since the first
frame, frames fed, window frames, reason) and the frame and simulated time at
which the model first became observable, its cameras, and the process time spent in
``observe`` (the online learner drops frames while it is busy).

Usage: ``python scripts/replay_rig.py BAG [--params-file PATH] [--window N]
[--frames auto|learned|features] [--stride K] [--until SECONDS] [--busy F]`` (``--stride 2``
keeps every second frame: a slower bridge, roughly).
"""

import os

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # one core, before numpy loads
os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import math  # noqa: E402
from dataclasses import replace  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from visuomotor_ros.core.rig import RigModel  # noqa: E402
from visuomotor_ros.learn_from_bag import (FRAME_SOURCES, frames_from_bag,  # noqa: E402
                                           learner_params_from_file)
from visuomotor_ros.nodes.learner import learner_config  # noqa: E402


def replay(frames, config, until=None, log=print, busy=0.0):
    """Feed ``frames`` ((stamp ns, features, pose) list) to a new RigModel of ``config``.

    With ``busy`` > 0 a frame is skipped while the model is still busy with an
    earlier one, for ``busy`` times the process time that one took (a node
    that drops frames while it computes; not deterministic).

    Returns
    -------
    dict
        ``frames`` and ``seconds`` (since the first frame) at the first
        observable frame (None if never), the model and ``cpu``: the process
        time (s) of every ``observe`` (not deterministic: for information).
    """
    model = RigModel(config)
    start = frames[0][0] if frames else 0
    reason = None
    cpu = []
    free = -math.inf
    for n, (stamp, features, pose) in enumerate(frames, 1):
        seconds = (stamp - start) * 1e-9
        if until is not None and seconds > until:
            break
        if seconds < free:
            continue
        clock = time.process_time()
        model.observe(features, pose)
        cpu.append(time.process_time() - clock)
        if busy > 0.0:
            free = seconds + busy * cpu[-1]
        status = model.status()
        text = 'observable' if model.observable else status.reason
        if text != reason:
            log('t=%6.2f s  %4d frames  %3d in window  %s'
                % (seconds, n, model.status().frames, text))
            reason = text
        if model.observable:
            return {'frames': n, 'seconds': seconds, 'model': model, 'cpu': cpu}
    return {'frames': None, 'seconds': None, 'model': model, 'cpu': cpu}


def main(argv=None):
    """Replay the bag; print the reasons and the time to observable."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('bag')
    parser.add_argument('--params-file', default='config/visuomotor.yaml')
    parser.add_argument('--frames', choices=FRAME_SOURCES, default='auto',
                        help="the bag's frames to replay (learn_from_bag's --frames)")
    parser.add_argument('--window', type=int, default=None, help='override rig_window')
    parser.add_argument('--stride', type=int, default=1, help='keep every k-th frame')
    parser.add_argument('--until', type=float, default=None, help='stop after (s)')
    parser.add_argument('--busy', type=float, default=0.0,
                        help='skip frames while busy for this many times the process time '
                        'of the last frame (0: feed every frame)')
    args = parser.parse_args(argv)
    params = learner_params_from_file(args.params_file)
    if args.window is not None:
        params = replace(params, rig_window=args.window)
    frames, source, unpaired = frames_from_bag(args.bag, params, args.frames)
    frames = frames[::args.stride]
    print('%d frames (%s, %d without a hand pose), rig window %d'
          % (len(frames), source, unpaired, params.rig_window))
    result = replay(frames, learner_config(params).rig, args.until, busy=args.busy)
    cpu = result['cpu']
    print('CPU in observe: %.2f s in all, %.2f s at most (one frame), %d frames over 0.1 s'
          % (sum(cpu), max(cpu, default=0.0), sum(c > 0.1 for c in cpu)))
    if result['frames'] is None:
        print('never observable')
        return 1
    print('observable at frame %d, %.2f s' % (result['frames'], result['seconds']))
    model = result['model']
    K = model.intrinsics()
    print('intrinsics (fx, fy, skew, cx, cy) per camera:',
          K[:, [0, 1, 0, 0, 1], [0, 1, 1, 2, 2]].round(1).tolist())
    print('baseline %.4f m, reprojection RMS %.3g px'
          % (float(np.linalg.norm(np.diff(model.camera_poses()[:, :3, 3], axis=0))),
             model.status().reprojection_rms_px))
    return 0


if __name__ == '__main__':
    sys.exit(main())
