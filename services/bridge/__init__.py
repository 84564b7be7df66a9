"""The rover-side bridge: frame sources (sim, TUM, rosbag, live ROS 2) paced onto Zenoh with
poses and corrections; numpy, OpenCV and Zenoh only (never torch)."""
