"""The rover side stays light: the bridge's whole import chain, CLI included, loads no torch."""

import subprocess
import sys

PROBE = """
import sys
from crossmaps.cli import build_parser
build_parser().parse_args(["bridge", "--source", "sim:small-clean"])
import crossmaps.services.bridge.node
from crossmaps.services.bridge.sources import open_source
for uri in ("sim:small-clean", "tum:tests/data/tum-fr1-xyz-4"):
    with open_source(uri) as source:
        next(iter(source))
import crossmaps.services.bridge.sources.ros2, crossmaps.services.bridge.sources.rosbag
heavy = sorted(m for m in ("torch", "open_clip", "fastapi", "sentence_transformers")
               if m in sys.modules)
print(",".join(heavy) or "light")
"""


def test_bridge_imports_no_torch():
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.strip() == "light", out.stdout + out.stderr
