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


def test_bridge_offers_no_shared_memory_unless_asked():
    """Receivers keep every SHM segment they ever mapped (eclipse-zenoh/zenoh#2787): a bridge,
    which reboots with its rover, must not hand the mapper a new segment each time."""
    from crossmaps.cli import build_parser
    from crossmaps.shared.transport import flags_from_args

    parser = build_parser()

    def shm(*argv: str) -> bool:
        return flags_from_args(parser.parse_args(list(argv))).shared_memory

    assert not shm("bridge", "--source", "sim:small-clean")
    assert shm("bridge", "--source", "sim:small-clean", "--shm")
    assert shm("mapper")
    assert not shm("mapper", "--no-shm")
