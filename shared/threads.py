"""One thread for the numeric libraries of a process whose parallelism is its own.

torch (OpenMP), OpenCV and OpenBLAS each start a pool as wide as the machine. A mapper, an
evaluation or a simulated rover runs many small operations, on a host shared with other
services: there the pools' waits cost more than they give (fusion took 35x longer on two
threads than on one of a busy 2-core machine), and a matrix product's last bits depend on the
thread count, so one pool width for all keeps the same frames giving the same map.
"""

from __future__ import annotations

import cv2
from threadpoolctl import threadpool_limits


def one_thread_numerics() -> None:
    """torch, OpenCV and BLAS on one thread each, for the rest of this process."""
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    threadpool_limits(1)
