# Parameters of the visuomotor graph (bridge, tracker, learner, servo).
# `/**:` applies to every node (in any namespace); `/**/<node>:` to one node.
# Values outside a parameter's range are refused (the node exits with code 2).
/**:
  ros__parameters:
    use_sim_time: true

/**/bridge:
  ros__parameters:
    camera_rate: 30.0
    real_time_factor: 1.0
    width: 640
    height: 480
    # Safety: goals whose hand position leaves this box (m, base_link) are rejected,
    # as are goals stamped more than max_goal_age (s) away from the simulated time.
    workspace_min: [0.25, -0.6, 0.15]
    workspace_max: [1.0, 0.6, 1.0]
    max_goal_age: 5.0
    # Lens distortion per camera, plumb_bob (k1, k2, p1, p2, k3) as in CameraInfo's D, and
    # a smooth unmodelled warp (px) of both cameras that CameraInfo cannot express; all 0:
    # pinhole cameras. Live, e.g. the learner's own model family:
    #   ros2 param set /bridge left_distortion "[-0.25, 0.05, 0.001, 0.001, 0.0]"
    left_distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
    right_distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
    warp_px: 0.0

/**/tracker:
  ros__parameters:
    # Reliable: on loopback, best-effort 640x480 images lose fragments under load,
    # and every lost image is a lost frame for the learner.
    qos_reliability: reliable

/**/learner:
  ros__parameters:
    # hybrid: the global rig model (both cameras and their lens distortion, in the hand
    # frame) with an image residual field; rig: the rig model alone; extended / paper:
    # the paper's tiles only (docs/rig_model.md).
    mode: hybrid
    rig_window: 40          # rig model: keyframes in its sliding window
    rig_loss: cauchy
    rig_distortion: true
    # Tile coding of the tile modes (Eqs. 17-18), the paper's: 32 px per coordinate
    # Lx, Ly, Rx, Ry, 32 tilings.
    tile_widths: [32.0, 32.0, 32.0, 32.0]
    tilings: 32
    capacity: 16384
    queue_length: 48        # visited states kept for pairing (Sec. VII)
    budget: 30000           # rank-1 updates per frame, at most
    min_pixel_change: 2.0   # px
    forgetting: 1.0
    image_width: 640
    image_height: 480
    pose_source: joint_states   # or: pose (a PoseStamped topic, pose_topic)
    # The hand's forward kinematics: standard DH, Barrett WAM 7-DOF.
    joint_names: [wam_joint_1, wam_joint_2, wam_joint_3, wam_joint_4, wam_joint_5,
                  wam_joint_6, wam_joint_7]
    dh_a: [0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0]
    dh_alpha: [-1.5707963267948966, 1.5707963267948966, -1.5707963267948966,
               1.5707963267948966, -1.5707963267948966, 1.5707963267948966, 0.0]
    dh_d: [0.0, 0.0, 0.55, 0.0, 0.30, 0.0, 0.06]
    dh_offset: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    joint_lower: [-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0]
    joint_upper: [2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0]
    base_height: 0.346
    checkpoint_path: ''     # e.g. /tmp/visuomotor_learner.npz
    checkpoint_period: 60.0

/**/servo:
  ros__parameters:
    mode: idle              # idle | explore | servo (live)
    tolerance: 1.0          # px, mean absolute image error of the inlier targets
    outlier_threshold: 5.0  # px: a target above it and 3x the median error is an outlier
    confidence_threshold: 0.02
    feature_timeout: 0.5    # s of simulated time
    max_translation: 0.05   # m per step
    max_rotation: 0.15      # rad per step
    # Safety: servo goals are clamped into this box (m, base_link), exploration goals
    # outside it refused; refused goals back off (retry_backoff * 2^(n-1) s, at most _max).
    workspace_min: [0.25, -0.6, 0.15]
    workspace_max: [1.0, 0.6, 1.0]
    retry_backoff: 0.5
    retry_backoff_max: 8.0
    features_frame: left_camera_optical   # '' accepts features in any frame
    image_width: 640
    image_height: 480
    explore_max_rotation: 0.3
    explore_max_translation: 0.10
    explore_dwell: 0.3
    explore_seed: 0
    pose_source: joint_states
    joint_names: [wam_joint_1, wam_joint_2, wam_joint_3, wam_joint_4, wam_joint_5,
                  wam_joint_6, wam_joint_7]
    dh_a: [0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0]
    dh_alpha: [-1.5707963267948966, 1.5707963267948966, -1.5707963267948966,
               1.5707963267948966, -1.5707963267948966, 1.5707963267948966, 0.0]
    dh_d: [0.0, 0.0, 0.55, 0.0, 0.30, 0.0, 0.06]
    dh_offset: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    joint_lower: [-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0]
    joint_upper: [2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0]
    base_height: 0.346

/**/visualizer:
  ros__parameters:
    # The overlay and markers (sim.launch.py starts it; visualizer:=false leaves it out).
    # The simulation's ground truth (truth/* markers): false on a robot.
    ground_truth: true
    period: 0.1             # s between overlays, at most
