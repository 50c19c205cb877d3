"""visuomotor_ros: uncalibrated, learned 6-DOF visual servoing for ROS 2."""
