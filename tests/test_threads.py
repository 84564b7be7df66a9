"""`one_thread_numerics`: every numeric pool of the process at one thread afterwards."""

from __future__ import annotations

import json
import subprocess
import sys

PROBE = """
import json, cv2, torch
from threadpoolctl import threadpool_info
from crossmaps.shared.threads import one_thread_numerics
one_thread_numerics()
print(json.dumps({"pools": [p["num_threads"] for p in threadpool_info()],
                  "torch": torch.get_num_threads(), "cv2": cv2.getNumThreads()}))
"""


def test_every_pool_is_left_at_one_thread() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         check=True, env={"OMP_NUM_THREADS": "2", "PATH": ""})
    seen = json.loads(out.stdout)
    assert seen["pools"] and set(seen["pools"]) == {1}
    assert (seen["torch"], seen["cv2"]) == (1, 1)
