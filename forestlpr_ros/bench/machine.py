"""What the benchmarks say about the machine they ran on (figures depend on it)."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU's model name (``lscpu``'s "Model name"), or the platform's processor string."""
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> float | None:
    """The 1-minute load average (other work sharing the cores), where the OS reports it."""
    return round(os.getloadavg()[0], 2) if hasattr(os, 'getloadavg') else None
