"""Experiments 1 and 2 (Fig. 4, Fig. 6) in short, on the rig arms.

Seed 0, projected features with 0.1 px noise, the ``rig`` arm (the hybrid's
rig model alone, the cheaper of the two; the tile arms take thousands of
frames, which the full runs report): after ``FRAMES`` frames its prediction
at s1 has settled, near the protocol's floor, and after the grasp change it
settles again within ``AFTER`` frames. The thresholds are the values measured on
seed 0 plus the margins stated beside them; the counting of updates (2 per
frame that sees the followed target) is checked exactly. These runs take
minutes, not seconds: the rig model's linear start is refused or fails on
every frame from ~78 to ~90 of this protocol, at 1-6 s each (reported to the
rig model's owner).
"""

import numpy as np
import pytest

from visuomotor_ros.experiments import adaptation, convergence

FRAMES = 200
AFTER = 60
#: Measured on seed 0: settled at frame 91 (the rig model's start needs the second
#: excursion's rotation), margin 20 frames.
SETTLE_FRAMES = 110
#: Measured: final 0.111 px against a floor of 0.129 px (-0.018 px); the bound is the
#: goal of issue 10 (0.02 px above the floor), a margin of 0.038 px.
ABOVE_FLOOR_PX = 0.02
#: Measured: settled again 1 frame after the change (one alarm); margin 9 frames.
RESETTLE_FRAMES = 10


@pytest.fixture(scope='module')
def fig4():
    source, state, _, tests, followers = convergence.start_run(0, 'projected', ('rig',), 20)
    try:
        floor = convergence.floor_error(source.robot, source.target, state, tests)
        convergence.run_frames(source, followers, source.robot.home, tests, FRAMES - 1,
                               'test fig. 4')
        seen = source.frames
    finally:
        source.close()
    return followers[0], floor, seen


def test_rig_arm_updates_are_two_per_frame_that_sees_the_target(fig4):
    follower, _, frames = fig4
    assert len(follower.records) == frames, 'target 0 stays in view in this protocol'
    assert [r['updates'] for r in follower.records] == list(range(2, 2 * frames + 1, 2))


def test_rig_arm_settles_at_s1_near_the_floor(fig4):
    follower, floor, _ = fig4
    part = convergence.summarise(*follower.columns())
    print('\nrig, seed 0: settles at frame %s (%s updates), final %.4f px, floor %.4f px'
          % (part['settle_frames'], part['settle_updates'], part['final_error_px'], floor))
    assert part['settle_frames'] is not None and part['settle_frames'] <= SETTLE_FRAMES
    assert part['final_error_px'] - floor <= ABOVE_FLOOR_PX
    assert np.isfinite(follower.records[-1]['error_px'])


def test_rig_arm_settles_again_after_the_grasp_change():
    report, _, _, _ = adaptation.run_seed(0, FRAMES, AFTER, ('rig',), tests=20)
    part = report['rig']
    print('\nrig, seed 0: re-settles %s frames after the change (%s updates), alarms %d'
          % (part['resettle_frames'], part['resettle_updates'], part['change_alarms']))
    assert part['resettle_frames'] is not None and part['resettle_frames'] <= RESETTLE_FRAMES
    assert part['change_alarms'] >= 1
