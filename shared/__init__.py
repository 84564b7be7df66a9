"""What every service shares: typed configuration, geometry, the tile layout, the wire format and
Zenoh keys, transport (sessions, the router), logging, health counters and the simulator."""
