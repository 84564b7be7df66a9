"""ROS 2 over Zenoh without a ROS install: the wire formats of rmw_zenoh (Humble to Rolling) and
zenoh-bridge-ros2dds (`keys`). The emulated rover that publishes as they do is
`crossmaps.tools.ros2_emulator`.

The live bridge source built on these is `crossmaps.services.bridge.sources.ros2` (`ros2:`).
"""
