"""A pybullet world: the 7-DOF WAM, an eye-in-hand stereo rig, a table with targets.

The stand-in for the paper's robot (Sec. VIII): a Barrett WAM holding two
webcams. Nothing here imports rclpy; :mod:`visuomotor_ros.nodes.bridge` wraps
a :class:`WamWorld` in a ROS 2 node.

The rooms
---------
* :mod:`.config`: what defines a world (:class:`CameraSpec`, :class:`RigSpec`,
  :class:`Grasp`, :class:`WorldConfig`).
* :mod:`.lens`: one camera's image formation (:class:`Lens`: pinhole,
  plumb_bob, the unmodelled warp, their inverse).
* :mod:`.motion`: the arm's motion (:func:`solve_ik`, trajectories, :class:`Arm`).
* :mod:`.scene`: the pybullet bodies (:func:`load_scene`, :class:`PybulletScene`).
* :mod:`.rendering`: the images (TinyRenderer's window, the ray-cast table,
  compositing, the lens through ``cv2.remap``: :class:`Renderer`).
* :mod:`.ground_truth`: the true cameras and targets (:class:`GroundTruth`).
* :mod:`.world`: :class:`WamWorld`, which composes them.

Frames and conventions
----------------------
* B, the base frame: the robot's mounting plane (the table top), x forward, z up.
* S, the hand frame: DH frame 7 of the WAM, the flange (``wam_hand`` in the URDF),
  ``^B E_S = core.kinematics.forward_kinematics(q)``.
* G, the rig frame: ``^S E_G = Tz(standoff) Rz(-pi/2) . grasp`` where
  ``grasp = T(offset) Ry(pan) Rx(tilt)`` (identity until :meth:`WamWorld.set_grasp`).
  Its axes are the optical axes of a camera centred on the rig: z along the
  tool axis, x to the image's right, y to the image's bottom (upright images in
  the ready pose).
* L and R, the camera (optical) frames: x right, y down, z forward (ROS's
  ``*_optical`` convention). ``^G E_L = T(-b/2, 0, 0) Ry(+toe_in) Rx(-tilt)``,
  ``^G E_R = T(+b/2, 0, 0) Ry(-toe_in) Rx(-tilt)``: toe-in turns both cameras
  towards each other, positive tilt pitches both down.
* Pixels: the pinhole model ``(u, v, 1) ~ K . (X, Y, Z)`` in the optical frame,
  with the centre of pixel (column u, row v) at integer coordinates (u, v); the
  image's top-left pixel is (0, 0) and the principal point defaults to
  ``((W - 1) / 2, (H - 1) / 2)``. The OpenGL projection handed to TinyRenderer
  is built from K so that rendered images obey this (checked by the tests).
* Lens distortion (:class:`Lens`, off by default): per camera, OpenCV's plumb_bob
  ``(k1, k2, p1, p2, k3)`` on the normalised coordinates (``cv2.projectPoints``,
  CameraInfo's D), then an optional smooth "unmodelled" warp of ``warp_px`` pixels
  that no CameraInfo model expresses. The image is the pinhole render of a wider
  view, bodies supersampled 2 x, remapped with ``cv2.remap`` through maps that
  send each distorted pixel to its undistorted source (computed once per lens
  change); the ground truth goes through the same lens.

Ground truth for tests and experiments (never for the learner): per camera K,
the lens, ``^S E_C`` and the 3x4 matrix ``M = K . ^C E_S`` (the pinhole pixel ~
``M @ [P_S; 1]``; the observed one :meth:`WamWorld.pixels_from_hand_points`),
the targets' positions in B and the hand pose ``^B E_S``.
"""

from visuomotor_ros.simulation.config import (CameraSpec, check_positive, check_side, Grasp,
                                              RigSpec, rotation_x, rotation_y, rotation_z,
                                              SIDES, WorldConfig)
from visuomotor_ros.simulation.ground_truth import GroundTruth, project_points
from visuomotor_ros.simulation.lens import (check_distortion, check_warp, distort_normalised,
                                            DISTORTION_LIMITS, DISTORTION_NAMES,
                                            DISTORTION_WORLDS, intrinsics_matrix, Lens,
                                            MAX_CANVAS_SCALE, MAX_WARP_PX, NO_DISTORTION,
                                            WARP_CYCLES, WARP_PHASES)
from visuomotor_ros.simulation.motion import (Arm, clearance_reason, frames_with_base,
                                              geometric_jacobian, IK_ANGLE_TOLERANCE,
                                              IK_POSITION_TOLERANCE, IKResult, MotionStatus,
                                              PEAK_SPEED, pose_error, reach_reason, solve_ik,
                                              TABLE_CLEARANCE)
from visuomotor_ros.simulation.rendering import (BACKGROUND, CLEAR_DEPTH, LENS_SUPERSAMPLING,
                                                 opengl_projection, opengl_view, Renderer)
from visuomotor_ros.simulation.scene import grey_texture, load_scene, PybulletScene, tga_bytes
from visuomotor_ros.simulation.world import WamWorld

__all__ = [
    'Arm', 'BACKGROUND', 'CameraSpec', 'check_distortion', 'check_positive', 'check_side',
    'check_warp', 'CLEAR_DEPTH', 'clearance_reason', 'distort_normalised', 'DISTORTION_LIMITS',
    'DISTORTION_NAMES', 'DISTORTION_WORLDS', 'frames_with_base', 'geometric_jacobian', 'Grasp',
    'grey_texture', 'GroundTruth', 'IK_ANGLE_TOLERANCE', 'IK_POSITION_TOLERANCE', 'IKResult',
    'intrinsics_matrix', 'Lens', 'LENS_SUPERSAMPLING', 'load_scene', 'MAX_CANVAS_SCALE',
    'MAX_WARP_PX', 'MotionStatus', 'NO_DISTORTION', 'opengl_projection', 'opengl_view',
    'PEAK_SPEED', 'pose_error', 'project_points', 'PybulletScene', 'reach_reason', 'Renderer',
    'RigSpec', 'rotation_x', 'rotation_y', 'rotation_z', 'SIDES', 'solve_ik', 'TABLE_CLEARANCE',
    'tga_bytes', 'WamWorld', 'WARP_CYCLES', 'WARP_PHASES', 'WorldConfig',
]
