"""Training progress: SB3's progress bar on a terminal, plain periodic lines when the output is a file or a pipe."""

import sys
import time
from typing import TextIO

from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}"


class PlainProgressCallback(BaseCallback):
    """
    One line per ``fraction`` of the run or per ``interval_seconds`` of wall time (whichever comes first), and one at
    the end: ``progress: 2000/20000 steps (10%), 35 steps/s, elapsed 0:00:57, eta 0:08:34``.

    :param fraction: share of the run between two lines
    :param interval_seconds: longest wall time between two lines
    :param stream: where the lines go (default: standard output)
    """

    def __init__(self, fraction: float = 0.1, interval_seconds: float = 60.0, stream: TextIO | None = None):
        super().__init__()
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        if interval_seconds <= 0:
            raise ValueError(f"interval_seconds must be > 0, got {interval_seconds}")
        self.fraction = fraction
        self.interval_seconds = interval_seconds
        self.stream = stream
        self._total = 0
        self._done = 0
        self._start = 0.0
        self._last_time = 0.0
        self._last_done = 0

    def _on_training_start(self) -> None:
        self._total = int(self.locals["total_timesteps"] - self.model.num_timesteps)
        self._done = self._last_done = 0
        self._start = self._last_time = time.perf_counter()

    def _line(self) -> None:
        elapsed = time.perf_counter() - self._start
        rate = self._done / max(elapsed, 1e-9)
        eta = (self._total - self._done) / rate if rate > 0 else float("inf")
        percent = 100.0 * self._done / max(self._total, 1)
        eta_text = _clock(eta) if eta != float("inf") else "?"
        print(
            f"progress: {self._done}/{self._total} steps ({percent:.0f}%), {rate:.0f} steps/s, "
            f"elapsed {_clock(elapsed)}, eta {eta_text}",
            file=self.stream or sys.stdout,
            flush=True,
        )
        self._last_time, self._last_done = time.perf_counter(), self._done

    def _on_step(self) -> bool:
        self._done += self.training_env.num_envs
        now = time.perf_counter()
        if self._done - self._last_done >= self.fraction * self._total or now - self._last_time >= self.interval_seconds:
            self._line()
        return True

    def _on_training_end(self) -> None:
        if self._done != self._last_done:
            self._line()


def progress_callback(stream: TextIO | None = None) -> BaseCallback:
    """SB3's progress bar when ``stream`` (default: standard output) is a terminal, plain lines otherwise."""
    stream = stream or sys.stdout
    return ProgressBarCallback() if stream.isatty() else PlainProgressCallback(stream=stream)
