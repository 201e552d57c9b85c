"""No silence over 5 s on a terminal: a line when the command has printed nothing for
`EVERY` seconds, naming the program JAX is compiling and the time it has taken so far.

Progress lines go through a time-stamped `sys.stderr`; a thread prints the line, and a log
handler reads JAX's compile messages (`jax_log_compiles`) instead of printing them. Standard
library only at module level.
"""

from __future__ import annotations

import contextlib
import logging
import re
import sys
import threading
import time

#: Seconds without a line before one is printed (the promise is 5).
EVERY = 4.0
_START = re.compile(r"^Compiling (\S+?)(?: with| for|$)")
_DONE = re.compile(r"^Finished XLA compilation of (\S+)")


class _Stamped:
    """`stream`, remembering when it was last written to."""

    def __init__(self, stream):
        self._stream = stream
        self.last = time.monotonic()

    def write(self, text: str):
        self.last = time.monotonic()
        return self._stream.write(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


class _Compiles(logging.Handler):
    """What JAX is compiling now, from its log (nothing of it is printed)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.now: dict[str, float] = {}

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if m := _START.match(text):
            self.now[m[1]] = time.monotonic()
        elif m := _DONE.match(text):
            self.now.pop(m[1], None)
        elif not (text.startswith("Finished ") or "compilation cache" in text
                  or "persistent cache" in text) and record.levelno >= logging.WARNING:
            print(f"jax: {text}", file=sys.stderr)  # JAX's own warnings still show


@contextlib.contextmanager
def heartbeat(prog: str, on: bool):
    """While the block runs (and `on`), a line on stderr whenever `EVERY` seconds pass
    without one."""
    if not on:
        yield
        return
    stamped = _Stamped(sys.stderr)
    compiles = _Compiles()
    logger = logging.getLogger("jax")
    propagate, level = logger.propagate, logger.level
    logger.addHandler(compiles)
    logger.propagate = False  # JAX's compile log is read here, not printed
    logger.setLevel(logging.WARNING)
    sys.stderr = stamped
    stop = threading.Event()
    start = time.monotonic()
    said = []  # the cache explained once

    def beat():
        while not stop.wait(0.25):
            now = time.monotonic()
            if now - stamped.last < EVERY:
                continue
            if compiles.now:
                name, since = max(compiles.now.items(), key=lambda kv: now - kv[1])
                why = "" if said else ("; the first run on a machine compiles, later runs "
                                       "load it from the cache")
                said.append(True)
                line = f"{prog}: compiling {name} ({now - since:.0f} s{why})"
            else:
                line = f"{prog}: working ({now - start:.0f} s so far)"
            print(line, file=stamped, flush=True)

    thread = threading.Thread(target=beat, name="sysid-jax heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=1.0)
        sys.stderr = stamped._stream
        logger.removeHandler(compiles)
        while _SET_ASIDE:
            logger.addHandler(_SET_ASIDE.pop())
        logger.propagate, logger.level = propagate, level


#: JAX's own log handlers, set aside while `heartbeat` reads the log.
_SET_ASIDE: list[logging.Handler] = []


def log_compiles() -> None:
    """Ask JAX to name what it compiles, for `heartbeat` to read (JAX's own handler, which
    its import adds, is set aside until the block ends)."""
    import jax

    logger = logging.getLogger("jax")
    for handler in list(logger.handlers):
        if not isinstance(handler, _Compiles):
            logger.removeHandler(handler)
            _SET_ASIDE.append(handler)
    jax.config.update("jax_log_compiles", True)
