"""Drivers between real robots and the Zenoh contract: cameras (OpenCV), flight controllers
(MAVLink) and ROS 2 systems (CDR over Zenoh)."""
