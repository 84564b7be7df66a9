"""The services, one package each: bridge (rover side, no torch), encoder, mapper and query. A
service imports `crossmaps.shared` and its own package, never another service."""
