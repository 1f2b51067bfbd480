"""Logging for every hapbridge command: one logger per module (``logging.getLogger(__name__)``),
configured once by the command line.

- On a terminal (or a file) each line carries a timestamp, the level and the
  module: ``2026-12-17 13:45:01.123 WARNING bridge.runtime.daemon: ...``.
- Under journald (systemd sets ``JOURNAL_STREAM`` to the device and inode of
  the stream it reads) lines carry no timestamp -- the journal adds its own --
  and start with the syslog priority (``<4>`` for a warning), which journald
  turns into the entry's priority.
- zenoh logs from Rust straight to the process' standard output;
  :func:`route_zenoh` points that file descriptor at a pipe whose lines a
  thread hands to the ``zenoh`` logger, so they reach the same handlers (and
  standard output keeps working for the commands' own summaries).

- A run started by hand also logs into its output folder's ``daemon.log``
  (:func:`log_to_file`), unless its standard error already goes to that very
  file (``hapbridge demo`` starts each site with its output redirected there,
  so the lines would be written twice) -- and not under journald, where the
  journal keeps the service's log (``journalctl -u hapbridge@SITE``).
- A command's closing error line (:func:`report_error`) goes to standard error
  as it is (with ``<3>`` under journald) and into the log file.

The human summaries the commands print stay on standard output; logging goes
to standard error.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
from pathlib import Path

LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}
_configured: list[logging.Handler] = []
_files: list[logging.Handler] = []
_zenoh_routed = False
LOGGERS = ("hapbridge", "zenoh")


class _Formatter(logging.Formatter):
    """Module names without the package prefix; the syslog priority under journald."""

    def __init__(self, journald: bool) -> None:
        fmt = "%(message)s" if journald else "%(asctime)s.%(msecs)03d %(levelname)s %(short)s: %(message)s"
        super().__init__(fmt, datefmt="%Y-%m-%d %H:%M:%S")
        self.journald = journald

    def format(self, record: logging.LogRecord) -> str:
        record.short = record.name.removeprefix("hapbridge.")
        text = super().format(record)
        if self.journald:
            return f"<{_SYSLOG_PRIORITY.get(record.levelno, 6)}>{record.short}: {text}"
        return text


class _LogFile(logging.FileHandler):
    """A log file whose first failed write (a full disk) stops it quietly: one line on
    standard error, never logging's traceback, and the run goes on logging elsewhere."""

    failed = False

    def emit(self, record: logging.LogRecord) -> None:
        if not self.failed:
            super().emit(record)

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 - logging's name
        if self.failed:
            return
        self.failed = True
        exc = sys.exc_info()[1]
        try:
            sys.stderr.write(f"hapbridge: {self.baseFilename} stopped ({exc}); the log goes on here only\n")
        except Exception:  # noqa: BLE001 - nowhere left to say it
            pass

    def close(self) -> None:
        try:
            super().close()
        except OSError:  # the last buffered lines cannot be written either (the file is closed all the same)
            pass


def _file_id(stream) -> tuple[int, int] | None:
    """(device, inode) of the file an open stream writes to, None when it has none."""
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return None
    return st.st_dev, st.st_ino


def under_journald(stream=None) -> bool:
    """True when ``stream`` (standard error by default) is connected to the journal."""
    ident = _file_id(stream if stream is not None else sys.stderr)
    return ident is not None and os.environ.get("JOURNAL_STREAM", "") == f"{ident[0]}:{ident[1]}"


def configure(level: str = "INFO", *, stream=None, file: Path | None = None) -> None:
    """Send the ``hapbridge`` (and ``zenoh``) loggers to ``stream`` and, optionally, a file.

    Calling it again replaces the handlers it installed before.

    Parameters
    ----------
    level : {"DEBUG", "INFO", "WARNING", "ERROR"}
    stream : text stream, optional
        Standard error by default.
    file : Path, optional
        A log file (always with timestamps), e.g. an output folder's ``daemon.log``.
    """
    stream = stream if stream is not None else sys.stderr
    handlers: list[logging.Handler] = [logging.StreamHandler(stream)]
    handlers[0].setFormatter(_Formatter(under_journald(stream)))
    if file is not None:
        fh = _LogFile(file, encoding="utf-8")
        fh.setFormatter(_Formatter(False))
        handlers.append(fh)
    for name in LOGGERS:
        logger = logging.getLogger(name)
        for h in _configured:
            logger.removeHandler(h)
        for h in handlers:
            logger.addHandler(h)
        logger.setLevel(level)
        logger.propagate = False
    for h in _configured:
        h.close()
    _configured[:] = handlers
    _files[:] = [h for h in handlers if isinstance(h, logging.FileHandler)]


def same_file(stream, path: Path) -> bool:
    """True when ``stream`` (an open file) writes into the file at ``path``."""
    try:
        st = os.stat(path)
    except OSError:
        return False
    return _file_id(stream) == (st.st_dev, st.st_ino)


def log_to_file(path: Path, *, stream=None) -> bool:
    """Also log (with timestamps) into ``path``, truncated -- unless ``stream``
    (standard error by default) already writes into that file. Returns whether
    a file handler was added.

    Call it after :func:`configure`, once the run's output folder has passed its
    start-up checks (so a refused run never truncates another run's log).
    """
    stream = stream if stream is not None else sys.stderr
    path = Path(path)
    if same_file(stream, path):
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = _LogFile(path, mode="w", encoding="utf-8")
    fh.setFormatter(_Formatter(False))
    for name in LOGGERS:
        logging.getLogger(name).addHandler(fh)
    _configured.append(fh)
    _files.append(fh)
    return True


def close_files() -> None:
    """Close the log files (the stream handler stays)."""
    for h in _files:
        for name in LOGGERS:
            logging.getLogger(name).removeHandler(h)
        h.close()
        if h in _configured:
            _configured.remove(h)
    _files.clear()


def report_error(text: str, *, stream=None) -> None:
    """A command's closing error line: on ``stream`` (standard error) as it is --
    ``<3>`` first under journald, so the journal marks it an error -- and in every
    log file :func:`configure` or :func:`log_to_file` opened."""
    stream = stream if stream is not None else sys.stderr
    prefix = f"<{_SYSLOG_PRIORITY[logging.ERROR]}>" if under_journald(stream) else ""
    print(prefix + text, file=stream)
    if _files:
        record = logging.LogRecord("hapbridge.cli", logging.ERROR, __file__, 0, "%s", (text,), None)
        for h in _files:
            h.handle(record)


_ZENOH_LINE = re.compile(r"^\S+\s+(TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:\S+\s+)?(\S+?):\s+(.*)$")
_ZENOH_LEVEL = {"TRACE": logging.DEBUG, "DEBUG": logging.DEBUG, "INFO": logging.INFO, "WARN": logging.WARNING,
                "ERROR": logging.ERROR}
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def route_zenoh(level: str = "warn") -> bool:
    """Route zenoh's log (``RUST_LOG``, else ``level``) into the ``zenoh`` logger.

    Once per process, before the first zenoh session opens. Returns False when
    it could not (no zenoh, no file descriptor 1); zenoh then logs nothing.
    """
    global _zenoh_routed
    if _zenoh_routed:
        return True
    try:
        import zenoh
    except ImportError:
        return False
    try:
        sys.stdout.flush()
        keep = os.dup(1)                 # the real standard output, for Python's own prints
        read_fd, write_fd = os.pipe()
        os.dup2(write_fd, 1)             # what Rust writes to fd 1 goes into the pipe
        os.close(write_fd)
        sys.stdout = os.fdopen(keep, "w", buffering=1, encoding=sys.stdout.encoding or "utf-8")
    except (OSError, AttributeError, ValueError):
        return False
    threading.Thread(target=_forward_zenoh, args=(read_fd,), name="hapbridge-zenoh-log", daemon=True).start()
    zenoh.init_log_from_env_or(level)
    _zenoh_routed = True
    return True


def _forward_zenoh(fd: int) -> None:
    """Read zenoh's lines from the pipe and log them (never blocks on anything else)."""
    logger = logging.getLogger("zenoh")
    with os.fdopen(fd, "r", encoding="utf-8", errors="replace") as pipe:
        for line in pipe:
            line = _ANSI.sub("", line).rstrip()
            if not line:
                continue
            m = _ZENOH_LINE.match(line)
            if m:
                logger.log(_ZENOH_LEVEL[m.group(1)], "%s: %s", m.group(2), m.group(3))
            else:
                logger.info("%s", line)
