"""Bridge frame sources: recordings and the simulator as one stream of `SourceFrame`s.

Open one by URI: `open_source("tum:DIR")`, `open_source("rosbag:PATH")`,
`open_source("sim:SCENARIO")`; each backend module is imported only when its scheme is opened.
"""

from crossmaps.services.bridge.sources.base import (
    FrameSource,
    PoseTrack,
    SourceError,
    SourceFrame,
    available_schemes,
    open_source,
    register_source,
)

__all__ = [
    "FrameSource",
    "PoseTrack",
    "SourceError",
    "SourceFrame",
    "available_schemes",
    "open_source",
    "register_source",
]
