"""Pure-numpy core: every equation of the paper, no ROS import.

Modules, by the paper's sections:

- ``visuomotor``: Eqs. 3-12, the 36 parameters, regressor rows and prediction.
- ``rls``: Eqs. 13-16, rank-1 recursive least squares, batched over tiles.
- ``tiles``: Eqs. 17-18, tile coding of the 4-D stereo state.
- ``learner``: Sec. V and VII, the learner and its modes (tiles, rig model, hybrid).
- ``tile_model``, ``tile_learner``: Sec. V and VII, per-camera tile models fed by the
  visited-state queue of ``pairing``; ``bootstrap``: a tile's first estimate (Sec. IV).
- ``rig_learner``: the learner's rig modes (the rig model with its image residual field).
- ``persistence``: the learner's files (checkpoints).
- ``rig``: the stereo rig under Eqs. 3-12 (two projective cameras with lens
  distortion in the hand frame), learned online by a sliding-window bundle adjustment.
- ``solver``: Sec. VI, the Euclidean transform that aligns image points.
- ``geometry``: SE(3)/SO(3) helpers and the orientation error of Sec. VIII.
- ``kinematics``: standard-DH forward kinematics (the Barrett WAM by default).
"""
