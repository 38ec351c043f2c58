"""ROS 2 stage: the trained explorer as a ROS 2 node, the simulator as a ROS 2 robot, rosbag2 recordings.

Speaks ROS 2's wire protocol without a ROS installation (``aslam.ros2.transport``: DDS through the
``cyclonedds`` package, or rclpy where it imports); message types in ``aslam.ros2.msgs``; docs/ros2.md.
"""
