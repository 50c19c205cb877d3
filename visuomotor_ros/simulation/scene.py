"""The world's bodies in its own pybullet client: the WAM, the rig, the table, the targets.

:func:`load_scene` reads the scene YAML; :class:`PybulletScene` loads the
arm's URDF and builds the rig, the textured table top and the targets into a
``pybullet_utils.bullet_client.BulletClient`` (DIRECT, never the global
client), and pushes the arm's joint positions and the rig's pose to it.
"""

import os
import tempfile

import numpy as np
import pybullet
from pybullet_utils import bullet_client
import yaml

from visuomotor_ros.core.geometry import (check_finite, quaternion_from_rotation,
                                          transform_from)
from visuomotor_ros.core.kinematics import WAM_DH
from visuomotor_ros.paths import share_file
from visuomotor_ros.simulation.config import check_positive


def load_scene(path=None):
    """Return the scene description (dict) from YAML, ``sim/scene.yaml`` by default."""
    with open(path or share_file('sim', 'scene.yaml')) as stream:
        scene = yaml.safe_load(stream)
    names = [t['name'] for t in scene['targets']]
    if len(set(names)) != len(names):
        raise ValueError('target names must be unique, got %s' % names)
    for target in scene['targets']:
        check_finite('target %s position' % target['name'], target['position'], (3,))
        check_finite('target %s colour' % target['name'], target['rgb'], (3,))
        check_positive('target %s radius' % target['name'], target['radius'])
    return scene


def grey_texture(pixels, texel_size, checker, grey, seed):
    """Return a desaturated RGB texture (pixels, pixels, 3) uint8: checker times smooth noise."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0.0, 1.0, size=(pixels // 16 + 2, pixels // 16 + 2))
    # Bilinear up-sampling of the coarse noise: smooth blobs, then fine grain on top.
    u = np.arange(pixels) / 16.0
    i = u.astype(int)
    w = u - i
    rows = coarse[i] * (1.0 - w)[:, None] + coarse[i + 1] * w[:, None]
    smooth = rows[:, i] * (1.0 - w) + rows[:, i + 1] * w
    cells = (np.arange(pixels) * texel_size // checker).astype(int)
    board = ((cells[:, None] + cells[None, :]) % 2).astype(float)
    value = 0.35 * board + 0.45 * smooth + 0.2 * rng.uniform(size=(pixels, pixels))
    level = grey[0] + (grey[1] - grey[0]) * value
    return np.repeat(np.round(level).astype(np.uint8)[:, :, None], 3, axis=2)


def tga_bytes(image):
    """Return an RGB image (H, W, 3) uint8 as an uncompressed TGA file (bytes)."""
    height, width = image.shape[:2]
    # Image type 2 (true colour), 24 bits per pixel, descriptor 0x20: row 0 at the top.
    header = bytes([0, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, width & 255, width >> 8,
                    height & 255, height >> 8, 24, 0x20])
    return header + np.ascontiguousarray(image[..., ::-1]).tobytes()


class PybulletScene:
    """The bodies of a world in its own pybullet client (DIRECT).

    Parameters
    ----------
    config : WorldConfig
        Its ``urdf``, ``rig`` and ``table_renderer`` (with 'raycast' the table
        is transparent to TinyRenderer).
    description : dict
        The scene (:func:`load_scene`).

    Attributes
    ----------
    client : BulletClient or None
        The client (None once closed).
    robot : int
        The arm's body; ``joint_indices`` its revolute joints, ``hand_index``
        the ``wam_hand`` link.
    table_height : float
        Height of the table top in B (m).
    table_box : array, shape (4,)
        The table's corner and size ``(x0, y0, sx, sy)`` in B (m).
    table_texture : array of uint8, shape (pixels, pixels)
        Its grey texture as TinyRenderer maps it (u along x -> columns, v along
        y -> rows from the bottom).
    static_boxes : array, shape (m, 2, 3)
        Axis-aligned boxes ``[min, max]`` of the targets and their blocks.
    dirty : bool
        True while the arm or the rig moved since the last :meth:`sync`.
    """

    def __init__(self, config, description):
        self.client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self.table_height = float(description['table']['top_height'])
        self.dirty = True
        self._load_arm(config.urdf or share_file('sim', 'wam.urdf'))
        self._build_rig(config.rig)
        self._build_table(description['table'], config.table_renderer)
        self.static_boxes = np.empty((0, 2, 3))
        for target in description['targets']:
            self._add_target(target)

    def _load_arm(self, urdf):
        """Load the arm's URDF; find its revolute joints (as many as the WAM's) and hand."""
        c = self.client
        self.robot = c.loadURDF(urdf, useFixedBase=True,
                                flags=pybullet.URDF_USE_INERTIA_FROM_FILE)
        self.joint_indices = []
        for j in range(c.getNumJoints(self.robot)):
            info = c.getJointInfo(self.robot, j)
            if info[2] == pybullet.JOINT_REVOLUTE:
                self.joint_indices.append(j)
            if info[12].decode() == 'wam_hand':
                self.hand_index = j
        if len(self.joint_indices) != WAM_DH.dof:
            raise ValueError('the URDF has %d revolute joints, expected %d'
                             % (len(self.joint_indices), WAM_DH.dof))

    def _build_rig(self, rig):
        """Create the rig's visual body: a bar and two camera housings, behind the optics."""
        half = rig.baseline / 2.0
        c = self.client
        shape = c.createVisualShapeArray(
            shapeTypes=[pybullet.GEOM_BOX] * 3,
            halfExtents=[[half + 0.02, 0.012, 0.01], [0.018, 0.015, 0.012],
                         [0.018, 0.015, 0.012]],
            visualFramePositions=[[0.0, 0.0, -0.05], [-half, 0.0, -0.02], [half, 0.0, -0.02]],
            rgbaColors=[[0.2, 0.2, 0.22, 1.0]] * 3)
        self.rig_body = c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape)

    def _build_table(self, table, table_renderer):
        """Create the table top: a textured grid of quads at the mounting plane.

        A grid rather than one quad: TinyRenderer scans each triangle's screen
        bounding box, so a few large triangles cost far more than many small ones.
        """
        cx, cy = table['centre']
        sx, sy = np.asarray(table['size']) / 2.0
        n = int(table.get('grid', 8))
        X, Y = np.meshgrid(np.linspace(cx - sx, cx + sx, n + 1),
                           np.linspace(cy - sy, cy + sy, n + 1), indexing='ij')
        vertices = np.stack([X.ravel(), Y.ravel(), np.full(X.size, self.table_height)], axis=1)
        uvs = np.stack([(X.ravel() - cx + sx) / (2.0 * sx), (Y.ravel() - cy + sy) / (2.0 * sy)],
                       axis=1)
        corner = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
        # Counter-clockwise seen from above: TinyRenderer culls back faces.
        indices = np.stack([corner, corner + n + 2, corner + 1,
                            corner, corner + n + 1, corner + n + 2], axis=1)
        c = self.client
        shape = c.createVisualShape(pybullet.GEOM_MESH, vertices=vertices.tolist(),
                                    indices=indices.ravel().tolist(), uvs=uvs.tolist(),
                                    normals=[[0.0, 0.0, 1.0]] * len(vertices),
                                    rgbaColor=[1.0, 1.0, 1.0, 1.0])
        self.table_body = c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape)
        spec = table.get('texture', {})
        pixels = int(spec.get('pixels', 512))
        image = grey_texture(pixels, 2.0 * max(sx, sy) / pixels, spec.get('checker', 0.1),
                             spec.get('grey', (80, 180)), spec.get('seed', 7))
        self.table_box = np.array([cx - sx, cy - sy, 2.0 * sx, 2.0 * sy])
        self.table_texture = image[:, :, 0]
        if table_renderer == 'raycast':
            c.changeVisualShape(self.table_body, -1, rgbaColor=[1.0, 1.0, 1.0, 0.0])
        self._load_texture(image)

    def _load_texture(self, image):
        """Give the table top the RGB texture ``image`` (through a temporary TGA file)."""
        with tempfile.TemporaryDirectory() as folder:
            path = os.path.join(folder, 'table.tga')
            with open(path, 'wb') as stream:
                stream.write(tga_bytes(image))
            texture = self.client.loadTexture(path)
        self.client.changeVisualShape(self.table_body, -1, textureUniqueId=texture)

    def _add_target(self, target):
        """Create a coloured sphere, on a grey block when it has a pedestal."""
        c = self.client
        position = np.asarray(target['position'], dtype=float)
        radius = float(target['radius'])
        shape = c.createVisualShape(pybullet.GEOM_SPHERE, radius=radius,
                                    rgbaColor=list(target['rgb']) + [1.0])
        box = [[position - radius, position + radius]]
        self.static_boxes = np.concatenate([self.static_boxes, box])
        c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape,
                          basePosition=position.tolist())
        height = float(target.get('pedestal', 0.0))
        if height > 0.0:
            block = c.createVisualShape(pybullet.GEOM_BOX,
                                        halfExtents=[0.02, 0.02, height / 2.0],
                                        rgbaColor=[0.55, 0.55, 0.55, 1.0])
            centre = np.array([position[0], position[1], self.table_height + height / 2.0])
            c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=block,
                              basePosition=centre.tolist())
            half = np.array([0.02, 0.02, height / 2.0])
            self.static_boxes = np.concatenate([self.static_boxes,
                                                [[centre - half, centre + half]]])

    def sync(self, q, base_from_rig):
        """Push the joint positions ``q`` (n,) and the rig pose ``^B E_G`` (4, 4) to pybullet."""
        c = self.client
        for index, value in zip(self.joint_indices, q):
            c.resetJointState(self.robot, index, float(value))
        c.resetBasePositionAndOrientation(self.rig_body, base_from_rig[:3, 3].tolist(),
                                          quaternion_from_rotation(base_from_rig[:3, :3]).tolist())
        self.dirty = False

    def body_boxes(self):
        """Return the axis-aligned boxes (m, 2, 3) of the targets, blocks and the arm's links."""
        boxes = [self.static_boxes]
        boxes += [np.array(self.client.getAABB(self.robot, link))[None]
                  for link in range(-1, self.client.getNumJoints(self.robot))]
        return np.concatenate(boxes)

    def link_frames(self):
        """Return pybullet's frames of the moving links and the hand (n + 1, 4, 4), in B.

        Call after :meth:`sync`.
        """
        frames = []
        for index in self.joint_indices + [self.hand_index]:
            state = self.client.getLinkState(self.robot, index, computeForwardKinematics=True)
            R = np.array(self.client.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            frames.append(transform_from(R, state[4]))
        return np.array(frames)

    def close(self):
        """Disconnect the pybullet client (idempotent)."""
        if self.client is not None:
            self.client.disconnect()
            self.client = None
