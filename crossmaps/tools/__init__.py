"""Tools that compose the services: the local stack (`crossmaps up`), evaluation, map export,
certificates and the access-control probe, fault injection, the lossy link, the crash VFS and
the emulated ROS 2 rover. Services never import from here."""
