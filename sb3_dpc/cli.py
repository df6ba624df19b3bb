"""Argument parsing shared by the entry points: argparse whose errors are one line and exit with status 2."""

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


class OneLineArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` printing ``<prog>: error: <message>`` on one line (no usage block), status 2."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {' '.join(message.split())}", file=sys.stderr)
        sys.exit(2)


def available_cores() -> int:
    """The CPU cores this process may use: its affinity mask where the OS has one, capped by a cgroup v2 CPU quota."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()
    except (OSError, ValueError):  # no cgroup v2 CPU controller here
        return cores
    return cores if quota == "max" else max(1, min(cores, math.ceil(int(quota) / int(period))))


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = "int"  # argparse names the type in "invalid int value: 'x'"
    return parse


positive_int = int_at_least(1)  # argparse type: an integer >= 1


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


positive_float.__name__ = "float"  # argparse names the type in "invalid float value: 'x'"


def torch_device(text: str) -> str:
    """argparse type: ``auto`` or a torch device string (``cpu``, ``cuda``, ``cuda:1``, ...)."""
    if text != "auto":
        import torch as th

        try:
            th.device(text)
        except RuntimeError as error:
            raise argparse.ArgumentTypeError(
                f"must be auto or a torch device such as cpu, cuda, cuda:1; got {text!r}"
            ) from error
    return text
