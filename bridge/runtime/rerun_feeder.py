"""rerun in a process of its own, so its work never holds the loop's GIL.

Measured on this machine (docs/arc_bridge.md, "Speed"): with rerun in the site's
process, 70-80 % of the loop's late steps started while the monitor thread was
sending a record chunk (~15 ms of calls per 500-row ARC slave chunk, single
calls into rerun took up to ~2 ms); with rerun off the same
pair's slave held p99 79 us. With rerun here (``bench.run arc-loop``, 2 x 60 s):
slave period error p99 1493 -> 625 us, overruns 2.67 -> 0.30 %. :class:`FeederSink` has the interface of
:class:`~hapbridge.bridge.runtime.rerun_sink.RerunSink` and forwards everything to
a child process (``python -m hapbridge.bridge.runtime.rerun_feeder``) that runs
the real sink: the site's process only pickles each chunk (a copy of ~0.4 MB)
and writes it to a pipe, from a thread of its own, so a slow or hung child can
hold nothing back. Past :data:`BACKLOG` chunks waiting for the pipe the oldest
are left out of rerun (counted in :attr:`FeederSink.skipped`, the site's
``loop.rerun_chunks_skipped``), never out of the records file, which the
monitor writes before it hands a chunk on: this is the one place where rerun
may fall behind.

The child ignores SIGINT and SIGTERM (a Ctrl-C in a terminal reaches the whole
process group: the daemon decides when monitoring ends) and ends at the end of
its input, flushing the recording: when the daemon closes the pipe, and when
the daemon dies (kill -9 included), so the ``.rrd`` holds everything the
child had received. It runs at the normal scheduler whatever the thread that
started it had.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from hapbridge.bridge.config import MonitorConfig
from hapbridge.bridge.runtime.rerun_layout import RerunLayout
from hapbridge.realtime import setup_thread

log = logging.getLogger(__name__)

BACKLOG = 4
"""Record chunks (500 steps each) that may wait for the pipe before the oldest is left out of
rerun: on a starved machine the live view skips ahead instead of holding anything back."""

START_TIMEOUT_S = 60.0
"""How long the child may take to import rerun and open its sinks."""

CLOSE_TIMEOUT_S = 15.0
"""How long, in all, the child may take to take what is queued and flush the recording once
told to stop; after that it is killed (a hung child must not hold up the daemon's exit)."""


class _Given:
    """A blueprint built before the layout crossed to the child (a layout's ``blueprint``
    may be any callable, a lambda among them, which does not pickle)."""

    def __init__(self, blueprint) -> None:
        self.blueprint = blueprint

    def __call__(self):
        return self.blueprint


class FeederSink:
    """The parent side: same calls as ``RerunSink``, carried out by the child.

    Parameters are those of ``RerunSink``; ``priority`` is the SCHED_FIFO
    priority of the writer thread (0: normal scheduler; a normal thread that
    holds the GIL while preempted would make the loop wait).

    Raises
    ------
    ValueError
        When the layout names a column the site does not record (the child's
        check, raised here).
    RuntimeError
        When the child could not start or open its sinks.
    """

    t0_ns = 0.0
    """Local clock time (ns) of the site's first step; sent with the first chunk."""

    def __init__(self, cfg: MonitorConfig, layout: RerunLayout, columns: list[str], rrd_path: Path,
                 *, recording_id: str | None = None, period_ns: int = 1_000_000, priority: int = 0) -> None:
        if layout.blueprint is not None:
            layout = dataclasses.replace(layout, blueprint=_Given(layout.blueprint()))
        self.priority = priority
        self.skipped = 0
        self.sent = 0
        """Chunks written whole into the pipe."""
        self.failed: str | None = None
        """Why the child stopped taking chunks (None while it takes them)."""
        self._queue: deque = deque()
        self._cond = threading.Condition()
        self._closing = False
        self.proc = subprocess.Popen([sys.executable, "-m", "hapbridge.bridge.runtime.rerun_feeder"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, close_fds=True)
        header = {"cfg": cfg, "layout": layout, "columns": list(columns), "rrd_path": str(rrd_path),
                  "recording_id": recording_id, "period_ns": int(period_ns)}
        try:
            pickle.dump(header, self.proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.proc.stdin.flush()
            reply = self._reply()
        except Exception as exc:  # noqa: BLE001 - no pipe, a layout that does not pickle, no answer
            self._kill()
            raise RuntimeError(f"the rerun process did not start ({type(exc).__name__}: {exc})") from None
        self.proc.stdout.close()
        if reply[0] != "ok":
            self._kill()
            raise (ValueError if reply[0] == "ValueError" else RuntimeError)(reply[1])
        self.messages: list[str] = list(reply[1])
        self._writer = threading.Thread(target=self._write_loop, name="hapbridge-rerun-writer", daemon=True)
        self._writer.start()

    def _reply(self):
        result: list = []

        def read() -> None:
            try:
                result.append(pickle.load(self.proc.stdout))
            except Exception:  # noqa: BLE001 - the child exited without answering: said below
                pass

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        reader.join(START_TIMEOUT_S)
        if not result:
            raise EOFError(f"no answer within {START_TIMEOUT_S:.0f} s" if reader.is_alive() else
                           f"it exited with code {self.proc.poll()}")
        return result[0]

    def _queued_chunks(self) -> int:
        """Chunks waiting for the pipe (call with ``_cond`` held)."""
        return sum(1 for x in self._queue if x[0] == "chunk")

    def _put(self, item) -> None:
        with self._cond:
            if self.failed is not None or self._closing:
                if item[0] == "chunk":
                    self.skipped += 1
                return
            if item[0] == "chunk":
                chunks = self._queued_chunks()
                while chunks >= BACKLOG:  # the oldest chunk goes; events and t0 stay
                    k = next(i for i, x in enumerate(self._queue) if x[0] == "chunk")
                    del self._queue[k]
                    self.skipped += 1
                    chunks -= 1
            self._queue.append(item)
            self._cond.notify()

    def log_chunk(self, data: np.ndarray) -> None:
        """Hand one chunk of records (rows = steps) to the child; never blocks."""
        self._put(("chunk", float(self.t0_ns), data))

    def log_event(self, t_s: float, kind: str, detail: str) -> None:
        self._put(("event", float(self.t0_ns), float(t_s), str(kind), str(detail)))

    def _write_loop(self) -> None:
        if self.priority > 0:
            setup_thread(self.priority)
        pipe = self.proc.stdin
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                item = self._queue.popleft()
            try:
                pickle.dump(item, pipe, protocol=pickle.HIGHEST_PROTOCOL)
                pipe.flush()
                if item[0] == "chunk":
                    self.sent += 1
            except (OSError, ValueError) as exc:  # the child died (BrokenPipe) or the pipe was closed
                with self._cond:
                    self.failed = f"{type(exc).__name__}: {exc}"
                    self.skipped += self._queued_chunks() + (item[0] == "chunk")
                    self._queue.clear()
                log.error("the rerun process stopped taking records (the run and its records go on): %s "
                          "(exit code %s)", self.failed, self.proc.poll())
                return

    def close(self) -> None:
        """Send what is queued, end the child's input and wait for it to flush the recording
        (at most :data:`CLOSE_TIMEOUT_S` in all, then the child is killed)."""
        deadline = time.monotonic() + CLOSE_TIMEOUT_S
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._writer.join(max(0.0, deadline - time.monotonic()))
        if self._writer.is_alive():  # blocked on a pipe the child does not read: killing it ends the write
            log.error("the rerun process took nothing for %.0f s; killed (run.rrd lacks the last %d chunk(s))",
                      CLOSE_TIMEOUT_S, self._queued_chunks() + 1)
            self._kill()
            self._writer.join(5.0)
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.error("the rerun process did not finish within %.0f s; killed (run.rrd may lack its end)",
                      CLOSE_TIMEOUT_S)
            self._kill()

    def _kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


def _serve() -> int:
    """The child: build the sink from the header, answer, then carry out every message until EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (AttributeError, OSError):
        pass
    source = sys.stdin.buffer
    answer = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # whatever rerun or Python print goes to the daemon's log, not into the answer pipe
    try:
        header = pickle.load(source)
    except Exception:  # noqa: BLE001 - the parent failed to send it (and says why) or died
        return 1
    from hapbridge.bridge.runtime.rerun_sink import RerunSink

    try:
        sink = RerunSink(header["cfg"], header["layout"], header["columns"], Path(header["rrd_path"]),
                         recording_id=header["recording_id"], period_ns=header["period_ns"])
        reply = ("ok", sink.messages)
    except ValueError as exc:
        sink, reply = None, ("ValueError", str(exc))
    except Exception as exc:  # noqa: BLE001 - the parent says why monitoring is off
        sink, reply = None, (type(exc).__name__, f"{type(exc).__name__}: {exc}")
    pickle.dump(reply, answer)
    answer.close()
    if sink is None:
        return 1
    errors = 0
    try:
        while True:
            try:
                item = pickle.load(source)
            except Exception:  # noqa: BLE001 - EOF: the daemon closed the pipe; else it died mid-message
                break
            sink.t0_ns = item[1]
            try:
                if item[0] == "chunk":
                    sink.log_chunk(item[2])
                else:
                    sink.log_event(*item[2:])
            except Exception as exc:  # noqa: BLE001 - one bad message must not end the recording
                errors += 1
                if errors == 1:
                    print(f"rerun monitoring: {type(exc).__name__}: {exc} (the recording goes on)", file=sys.stderr)
    finally:
        try:
            sink.close()
        except Exception as exc:  # noqa: BLE001 - e.g. the file writer died on a full disk
            print(f"rerun monitoring: the recording could not be finished ({type(exc).__name__}: {exc})",
                  file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(_serve())
