"""The machine a job ran on, as its record names it: floating-point results are reproducible on one CPU, not
across CPUs."""

from __future__ import annotations

import platform
from pathlib import Path

import torch


def machine() -> dict[str, str]:
    """What a job's floating-point results depend on besides its config and seed: the CPU, the instruction set that
    torch's kernels use on it, and the versions of torch and Python."""
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():  # Linux: the first core's fields
        first = cpuinfo.read_text().split("\n\n")[0]
        fields = dict(line.split(":", 1) for line in first.splitlines() if ":" in line)
        fields = {key.strip(): value.strip() for key, value in fields.items()}
        if "model name" in fields:
            cpu = f"{fields['model name']} (family {fields.get('cpu family')}, model {fields.get('model')}, " \
                  f"stepping {fields.get('stepping')})"
    return {"cpu": cpu, "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__,
            "python": platform.python_version()}
