"""Frame pacing shared by the DAQ doubles: absolute deadlines, bursts when late, skips beyond them."""

from __future__ import annotations

import threading
import time


class FrameStream:
    """Paces frames to absolute deadlines ``t0 + k / rate_hz``; when late, sends the
    frames due in one burst (up to ``max_burst``; beyond that conversions are
    skipped and the seq jumps, as an ADC whose FIFO overflowed)."""

    max_burst = 50

    def __init__(self, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be > 0")
        self.rate_hz = float(rate_hz)
        self.k = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self._streaming = threading.Event()
        self._streaming.set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.repeat_frames = False

    def start(self) -> None:
        self._t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._loop, name=type(self).__name__, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.is_set():
            if not self._streaming.is_set() or self.repeat_frames:
                if self.repeat_frames and self._streaming.is_set() and self.k > 0:
                    self._emit(self.k - 1, (self.k - 1) * period)  # the same seq again
                    time.sleep(period)
                else:
                    self._streaming.wait(0.01)
                self._t0 = time.perf_counter() - self.k * period  # resume without a burst
                continue
            now = time.perf_counter()
            due = int((now - self._t0) * self.rate_hz) + 1
            if due - self.k > self.max_burst:
                skipped = due - self.k - self.max_burst
                self.k += skipped
                self.frames_dropped += skipped
            while self.k < due and not self._stop.is_set():
                if not self._emit(self.k, self.k * period):
                    return
                self.k += 1
            delay = self._t0 + self.k * period - time.perf_counter()
            time.sleep(min(max(delay, 0.0002), 0.01))

    def _emit(self, k: int, t_s: float) -> bool:
        raise NotImplementedError

    def freeze(self) -> None:
        """Stop streaming (the firmware hangs; the transport stays up)."""
        self._streaming.clear()

    def resume(self) -> None:
        self._streaming.set()

    def repeat(self, on: bool = True) -> None:
        """Keep resending the current frame (same seq) instead of new ones."""
        self.repeat_frames = on

    def stop(self) -> None:
        self._stop.set()
        self._streaming.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        self._thread = None
