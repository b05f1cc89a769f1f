"""Cores kept out of deep idle while the car drives: Linux's PM QoS request.

At 30 fps the loop works ~4 ms and waits ~29: the cores fall into deep idle states between
frames and each frame pays their exit latency. While `/dev/cpu_dma_latency` is held open with
a value written, no core enters an idle state slower to leave than that many microseconds;
closing the file releases the request (the kernel does it too when the process dies).
Measured side by side (`edge-bench … --explore`, "cores held awake"): frame→command p50 −0.4
to −0.8 ms and less CPU per frame for the bundled EARLY-LSTM — unlike spinning threads, which
burn a core for the whole frame period."""

from __future__ import annotations

import contextlib
import os
import struct
from pathlib import Path

PM_QOS = Path("/dev/cpu_dma_latency")


@contextlib.contextmanager
def cores_held_awake(latency_us: int | None, path: Path = PM_QOS):
    """While inside, the PM QoS request for `latency_us` (None: no request) is in force where
    this process may write `path` (root, or a udev rule); yields whether it is."""
    if latency_us is None:
        yield False
        return
    try:
        descriptor = os.open(path, os.O_WRONLY)
    except OSError:
        yield False
        return
    try:
        os.write(descriptor, struct.pack("<i", latency_us))
        yield True
    finally:
        os.close(descriptor)
