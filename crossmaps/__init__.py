"""CrossMaps: confidence-aware open-vocabulary semantic mapping for rover fleets."""

__version__ = "0.1.0"
