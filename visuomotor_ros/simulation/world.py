"""The simulated WAM with its eye-in-hand stereo rig: the world that composes the rooms.

:class:`WamWorld` wires the arm's motion (:mod:`.motion`), the pybullet bodies
(:mod:`.scene`), the renderer (:mod:`.rendering`) and the ground truth
(:mod:`.ground_truth`) behind one API; it holds no computation of its own.
"""

import numpy as np

from visuomotor_ros.simulation.config import check_side, Grasp, SIDES, WorldConfig
from visuomotor_ros.simulation.ground_truth import GroundTruth
from visuomotor_ros.simulation.motion import Arm, clearance_reason
from visuomotor_ros.simulation.rendering import Renderer
from visuomotor_ros.simulation.scene import load_scene, PybulletScene


class WamWorld:
    """The simulated WAM with its eye-in-hand stereo rig, in its own pybullet client.

    Time is simulated and advances only through :meth:`step`; the arm moves only
    along joint-space trajectories executed over that time (it never jumps).
    Several worlds can live in one process.

    Parameters
    ----------
    config : WorldConfig
        The world; ``WorldConfig()`` gives the default rig, cameras and scene.

    Attributes
    ----------
    arm : Arm
        The joint state and its motion (:mod:`.motion`).
    truth : GroundTruth
        The true rig, grasp, lenses and targets (:mod:`.ground_truth`).
    scene : PybulletScene
        The bodies in the world's pybullet client (:mod:`.scene`).
    renderer : Renderer
        The cameras' images (:mod:`.rendering`).
    """

    def __init__(self, config=None):
        self.config = config if config is not None else WorldConfig()
        description = load_scene(self.config.scene)
        self.arm = Arm(self.config)
        self.truth = GroundTruth(self.config, description)
        self.scene = PybulletScene(self.config, description)
        self.renderer = Renderer(self.scene, self.config, self.truth.lenses, description)

    def close(self):
        """Disconnect the pybullet client (idempotent)."""
        self.scene.close()

    def __enter__(self):
        """Return the world, for ``with WamWorld() as world:``."""
        return self

    def __exit__(self, *exc_info):
        """Close the world."""
        self.close()

    # -- state -------------------------------------------------------------------------------
    @property
    def time_ns(self):
        """Simulated time in nanoseconds since the world started (int)."""
        return self.arm.time_ns

    @property
    def time(self):
        """Simulated time in seconds (float)."""
        return self.arm.time_ns * 1e-9

    @property
    def joint_names(self):
        """Joint names (tuple of 7 str), as in ``sensor_msgs/JointState``."""
        return self.arm.dh.names

    @property
    def joint_positions(self):
        """Current joint positions (7,) (rad); a copy."""
        return self.arm.q.copy()

    @property
    def joint_velocities(self):
        """Current joint velocities (7,) (rad/s); a copy."""
        return self.arm.qd.copy()

    @property
    def status(self):
        """The :class:`MotionStatus` of the last goal."""
        return self.arm.status

    @property
    def moving(self):
        """True while a motion is being executed."""
        return self.arm.moving

    @property
    def grasp(self):
        """The current :class:`Grasp`."""
        return self.truth.grasp

    @property
    def noise_std(self):
        """Standard deviation of the pixel noise (grey levels)."""
        return self.renderer.noise_std

    @property
    def image_size(self):
        """(width, height) of both cameras' images."""
        return self.config.camera.width, self.config.camera.height

    # -- ground truth ------------------------------------------------------------------------
    def hand_pose(self):
        """Return the hand pose ``^B E_S`` (4, 4) from the DH forward kinematics."""
        return self.arm.hand_pose()

    def intrinsics(self, side):
        """Return camera ``side``'s K (3, 3); a copy."""
        return self.truth.lens(side).matrix

    def lens(self, side):
        """Return camera ``side``'s :class:`Lens` (K, plumb_bob distortion, warp)."""
        return self.truth.lens(side)

    def distortion(self, side):
        """Return camera ``side``'s plumb_bob coefficients ``(k1, k2, p1, p2, k3)``, shape (5,)."""
        return np.array(self.truth.lens(side).distortion)

    @property
    def warp_px(self):
        """Amplitude (px) of the left camera's unmodelled warp (:meth:`set_warp` sets both)."""
        return self.truth.lenses['left'].warp_px

    def hand_from_rig(self):
        """Return the rig mounting ``^S E_G`` (4, 4), grasp change included."""
        return self.truth.hand_from_rig()

    def hand_from_camera(self, side):
        """Return ``^S E_C`` (4, 4) of camera ``side`` (optical frame)."""
        return self.truth.hand_from_camera(side)

    def base_from_camera(self, side):
        """Return ``^B E_C`` (4, 4) of camera ``side`` in the current configuration."""
        return self.hand_pose() @ self.truth.hand_from_camera(side)

    def camera_matrix(self, side):
        """Return ``M = K . ^C E_S`` (3, 4) (:meth:`GroundTruth.camera_matrix`)."""
        return self.truth.camera_matrix(side)

    def pixels_from_hand_points(self, side, points):
        """Return the observed pixels (N, 2) of points (N, 3) in S, through the whole lens."""
        return self.truth.pixels_from_hand_points(side, points)

    @property
    def target_names(self):
        """Names of the targets (tuple of str), in the order of :meth:`target_positions`."""
        return self.truth.target_names

    def target_positions(self):
        """Return the targets' centres in the base frame B, shape (N, 3); a copy."""
        return self.truth.targets.copy()

    def target_colours(self):
        """Return the targets' RGB colours (N, 3) in [0, 1], as in the scene file."""
        return self.truth.target_colours.copy()

    def target_radii(self):
        """Return the targets' radii (N,) (m)."""
        return self.truth.target_radii.copy()

    def target_positions_in_hand(self):
        """Return the targets' centres in the hand frame S, shape (N, 3)."""
        return self.truth.targets_in_hand(self.hand_pose())

    def target_pixels(self, side):
        """Return the ground-truth pixels (N, 2) of the targets' centres in camera ``side``.

        Through the lens: ``cv2.projectPoints`` with the camera's D, then the warp.
        """
        return self.truth.pixels_from_hand_points(side, self.target_positions_in_hand())

    def target_depths(self, side):
        """Return the targets' depths (N,) in camera ``side`` (m)."""
        return self.truth.target_depths(side, self.hand_pose())

    def pybullet_link_frames(self):
        """Return pybullet's frames of the 7 moving links and the hand (8, 4, 4), in B.

        Link i's frame is DH frame i-1 rotated by q_i (see ``sim/generate_wam_urdf.py``);
        the last is DH frame 7, the hand. For checking the URDF against the DH table.
        """
        self._sync()
        return self.scene.link_frames()

    # -- runtime changes ---------------------------------------------------------------------
    def set_grasp(self, pan=0.0, tilt=0.0, offset=(0.0, 0.0, 0.0)):
        """Change the grasp on the rig: pan/tilt it (rad) and shift it (m, rig frame).

        Absolute, not cumulative: ``set_grasp()`` restores the nominal mounting.
        """
        self.truth.grasp = Grasp(pan, tilt, offset)
        self.scene.dirty = True

    def set_focal_length(self, side, focal_length):
        """Change camera ``side``'s focal length (pixels, fx = fy); the principal point stays.

        Raises ``ValueError`` (and changes nothing) if the lens would not be
        invertible over the image with it (see :class:`Lens`).
        """
        self.set_lens(side, focal_length=focal_length)

    def set_distortion(self, side, coefficients):
        """Change camera ``side``'s plumb_bob distortion ``(k1, k2, p1, p2, k3)`` (5,).

        Raises ``ValueError`` (and changes nothing) for invalid coefficients or
        a lens not invertible over the image.
        """
        self.set_lens(side, distortion=coefficients)

    def set_warp(self, amplitude):
        """Change the unmodelled warp's amplitude (px, in [0, 5]) of both cameras."""
        lenses = {side: self.truth.changed_lens(side, warp_px=amplitude) for side in SIDES}
        for side in SIDES:
            self._install_lens(side, lenses[side])

    def set_lens(self, side, focal_length=None, distortion=None, warp_px=None):
        """Change camera ``side``'s focal length, distortion and warp at once (None: kept).

        The render's maps are recomputed once here when the lens is no pinhole
        (~0.5 s at 640 x 480), never per frame; nothing happens if nothing
        changes. Raises ``ValueError`` (and changes nothing) if the new lens is
        invalid (see :class:`Lens`).
        """
        self._install_lens(side, self.truth.changed_lens(side, focal_length, distortion,
                                                         warp_px))

    def _install_lens(self, side, lens):
        """Install camera ``side``'s new lens and its view (nothing to do if unchanged)."""
        if lens != self.truth.lenses[side]:
            self.truth.lenses[side] = lens
            self.renderer.set_lens(side, lens)

    def set_noise(self, std):
        """Set the standard deviation of the Gaussian pixel noise (grey levels, >= 0)."""
        self.renderer.set_noise(std)

    # -- motion ------------------------------------------------------------------------------
    def check_clearance(self, q):
        """Return '' if configuration ``q`` keeps the arm and the rig above the table, else why.

        Checks the joint origins from the elbow on, the flange and both cameras
        against the table top plus a 3 cm margin (:func:`clearance_reason`).
        """
        return clearance_reason(q, [self.truth.hand_from_camera(side) for side in SIDES],
                                self.scene.table_height, self.arm.dh)

    def move_to(self, goal, goal_id=None):
        """Plan and start a motion of the hand to ``goal`` = ``^B E_S`` (4, 4).

        :meth:`Arm.move_to`, refusing IK solutions that :meth:`check_clearance`
        refuses: returns the :class:`MotionStatus` ('moving' or 'unreachable'
        with the reason; an unreachable goal leaves the current motion
        untouched); raises ``ValueError`` if ``goal`` is not a rigid transform.
        """
        return self.arm.move_to(goal, goal_id, accept=self.check_clearance)

    def step(self, dt):
        """Advance simulated time by ``dt`` seconds (> 0), moving the arm along its motion."""
        if self.arm.step(dt):
            self.scene.dirty = True

    def stop(self):
        """Abandon the current motion: the arm stays where it is (velocities drop to 0)."""
        self.arm.stop()

    # -- rendering ---------------------------------------------------------------------------
    def _sync(self):
        """Push the joint positions and the rig pose to pybullet if they changed."""
        if self.scene.dirty:
            self.scene.sync(self.arm.q, self.hand_pose() @ self.truth.hand_from_rig())

    def render(self, side):
        """Render camera ``side``: an RGB image (H, W, 3) uint8 (row 0 at the top).

        While nothing moves (arm at rest, same grasp and lens) the noise-free
        render is reused; the pixel noise is drawn afresh every call, on the
        lens's (distorted) image.
        """
        check_side(side)
        self._sync()
        key = (self.arm.q.tobytes(), self.truth.grasp, self.truth.lenses[side])
        return self.renderer.render(side, key, self.base_from_camera(side))

    def render_stereo(self):
        """Return the left and right images (each (H, W, 3) uint8) of the same instant."""
        return self.render('left'), self.render('right')
