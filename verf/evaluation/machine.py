"""What machine a measurement ran on."""

from __future__ import annotations

import os
import platform
import sys


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = None
    torch = sys.modules.get("torch")  # only when something already loaded it: importing torch costs seconds
    if torch is not None and torch.cuda.is_available():
        gpu = torch.cuda.get_device_name(0)
    import cv2
    import numpy as np

    return {"cpu": cpu, "cores": os.cpu_count(), "gpu": gpu, "python": platform.python_version(),
            "platform": platform.platform(), "opencv": cv2.__version__, "numpy": np.__version__}
