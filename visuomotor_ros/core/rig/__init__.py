"""A global model of the stereo rig in the hand frame, learned online (under Eqs. 3-12).

Eq. 11 makes every state's 36 parameters a function of two things only: the
camera matrix ``M = K ^C E_S`` (3x4, hand frame S to pixels) and the state's
point P in S. :class:`RigModel` learns both cameras of a rigidly held stereo
rig, with lens distortion, from nothing but the tracked stereo features
``{id: (Lx, Ly, Rx, Ry)}`` and the forward-kinematics hand poses ``^B E_S``.

The targets are fixed in the base frame B between frames, so observation j of
frame f is ``u = pi_c(^B E_S(f)^-1 X_j)`` with an unknown base point ``X_j``.
The estimator is a bundle adjustment over a sliding window in recursive
information form. Its rooms:

- :mod:`.config`: :class:`RigConfig` (every setting, validated),
  :class:`RigStep` and :class:`RigStatus` (what it reports);
- :mod:`.camera`: the lens model (OpenCV's plumb_bob, as
  ``cv2.projectPoints``), projection with its Jacobians and triangulation
  (both compiled), and Eq. 11's parameters through the local affine
  linearisation of the lens;
- :mod:`.window`: the bounded window of frames (the most recent ones plus
  keyframes kept for their diversity of hand poses) and the bounded table of
  targets (least recently seen evicted first);
- :mod:`.start`: the start from nothing (the first-order hand-eye start from
  the stereo fundamental matrix, the lifted projective fallback);
- :mod:`.solver`: the robust (Cauchy, Huber or linear) Levenberg-Marquardt
  over both cameras (K 5, pose 6, distortion 4 each) and the base-frame
  points, the points eliminated by the Schur complement; the mounting fit;
- :mod:`.prior`: the information prior of the frames that left the window
  (decayed by ``prior_decay`` per eviction), so accuracy keeps growing at a
  bounded cost per frame;
- :mod:`.change`: change detection on the innovations of all targets (change
  alarms, gating, re-initialised targets, fresh starts);
- :mod:`.observability`: when the model can be trusted (excitation, the
  predicted pixel std at reference motions, the verdict);
- :mod:`.state`: checkpoints (``get_state`` / ``set_state``);
- :mod:`.model`: :class:`RigModel`, the orchestrator that composes them.
"""

from visuomotor_ros.core.rig.camera import (camera_from_matrix, distort, intrinsic_matrix,
                                            N_CAMERA, project, undistort)
from visuomotor_ros.core.rig.config import LOSSES, PHASES, RigConfig, RigStatus, RigStep
from visuomotor_ros.core.rig.model import parameters_or_nan, RigModel
from visuomotor_ros.core.rig.observability import reference_transforms
from visuomotor_ros.core.rig.state import FORMAT_VERSION

__all__ = ['camera_from_matrix', 'distort', 'FORMAT_VERSION', 'intrinsic_matrix', 'LOSSES',
           'N_CAMERA', 'parameters_or_nan', 'PHASES', 'project', 'reference_transforms',
           'RigConfig', 'RigModel', 'RigStatus', 'RigStep', 'undistort']
