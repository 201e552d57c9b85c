"""A simulated rig that speaks the wire protocol on a pseudo-terminal (no hardware needed).

`SimDevice` plays the firmware (docs/protocol.md, version 2) in a child process on a pty's master
side; the host opens `device.port` with pyserial. The plant is `accelerations` under RK4, two
steps a tick, the voltage held; time runs `speed` times the wall clock; faults are `corrupt`,
`drop` and `disconnect` (docs/design/rig.md).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import select
import signal
import subprocess
import sys
import time
import tty
from typing import no_type_check

from . import protocol as P

G = 9.81  # the same constant as sysid_jax._model.model.G (that module imports JAX)


@no_type_check  # the real-time path: no per-call checks
def accelerations(theta, q2: float, w1: float, w2: float, v: float) -> tuple[float, float]:
    """(q1dd, q2dd): `sysid_jax._model.model.accelerations` for plain floats (lab convention)."""
    a1, a2, a3, a4, a5, a6 = theta
    s, c = math.sin(q2), math.cos(q2)
    m11, m12, m22 = a1 + a2 * s * s, a3 * c, a2
    f1 = v - a5 * w1 - 2.0 * a2 * s * c * w1 * w2 + a3 * s * w2 * w2
    f2 = -a6 * w2 + a2 * s * c * w1 * w1 + a4 * G * s
    det = m11 * m22 - m12 * m12
    return (m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det


@no_type_check  # the real-time path: no per-call checks
def rk4_step(theta, y: tuple, v: float, h: float) -> tuple:
    """One RK4 step of (q1, q2, w1, w2) with the voltage `v` held."""
    def f(y):
        a, b = accelerations(theta, y[1], y[2], y[3], v)
        return (y[2], y[3], a, b)

    k1 = f(y)
    k2 = f(tuple(yi + 0.5 * h * ki for yi, ki in zip(y, k1, strict=True)))
    k3 = f(tuple(yi + 0.5 * h * ki for yi, ki in zip(y, k2, strict=True)))
    k4 = f(tuple(yi + h * ki for yi, ki in zip(y, k3, strict=True)))
    return tuple(yi + h / 6 * (p + 2 * q + 2 * r + s)
                 for yi, p, q, r, s in zip(y, k1, k2, k3, k4, strict=True))


class SimDevice:
    """The simulated rig, run in a process of its own. Use as a context manager; `port` (set
    by `start`) is the path to open with pyserial.

    **Arguments:**

    - `params`: `FurutaParams` or a 6-vector (lab convention); default `qube_servo2()`.
    - `rate`: loop rate [Hz]. `counts_per_rev`: encoder resolution (both joints).
    - `speed`: simulated seconds per wall-clock second (1 = real time).
    - `limit`: the device's own voltage limit [V].
    - `corrupt`, `drop`, `disconnect`, `seed`: faults (docs/design/rig.md).
    - `watchdog`: wall-clock seconds without a command after which the output is forced to 0
      (wall clock, not device time: it guards the link, whose stalls are wall-clock stalls).
    - `keep`: keep `sent` and `applied` (below); False for long runs, whose record grows by
      about 420 bytes per tick, 1.5 GB an hour at 1 kHz (the command line's simulated
      recording keeps none).

    **What the device did** (read while it runs or after `close`): `sent`, every telemetry
    frame written intact (what the host may record); `applied`, every (tick, volts) applied;
    `command` and `streaming`, the last command and whether it streams; `paused`, the
    pauses of its process (below).

    The firmware loop runs in a child Python process (`serve`), as a rig's microcontroller
    runs beside the host: a thread of the host's process would share its interpreter lock,
    and at a few times real time the two loops then starved each other (late ticks and a
    tripped watchdog on a loaded 2-core machine).
    The child is in a session of its own, so a Ctrl-C at the terminal reaches the host only,
    and it exits when the host's end of its control pipe closes. When the operating system
    pauses the child (a loaded or virtual machine) and it falls more than 20 ms behind the
    wall clock, its clocks stand still for the rest, as if the rig had been paused with it: a
    microcontroller never pauses, and racing through the missed ticks afterwards would
    outrun the host's schedule. A pause of the host alone still makes ticks late, as on a
    real rig.
    """

    def __init__(self, params=None, *, rate: int = 1000, counts_per_rev: int = 2048,
                 speed: float = 1.0, limit: float = 10.0, corrupt: float = 0.0,
                 drop: tuple[float, float] | None = None, disconnect: float | None = None,
                 seed: int = 0, watchdog: float = 0.25, keep: bool = True):
        if params is None:
            from .._model.model import qube_servo2

            params = qube_servo2()
        vec = params.to_vector() if hasattr(params, "to_vector") else params
        theta = [float(x) for x in vec]
        if len(theta) != 6:
            raise ValueError(f"`params` must hold 6 parameters, got {len(theta)}.")
        if not (speed > 0 and rate > 0):
            raise ValueError(f"`speed` and `rate` must be positive, got {speed} and {rate}.")
        self._config = {"theta": theta, "rate": int(rate), "cpr": int(counts_per_rev),
                        "speed": float(speed), "limit": float(limit),
                        "corrupt": float(corrupt),
                        "drop": None if drop is None else [float(d) for d in drop],
                        "disconnect": None if disconnect is None else float(disconnect),
                        "seed": int(seed), "watchdog": float(watchdog), "keep": bool(keep)}
        self.port: str | None = None
        self._proc: subprocess.Popen | None = None
        self._final: dict | None = None  # the device's last state, kept by `close`

    # -- lifecycle
    def start(self) -> SimDevice:
        if self._proc is not None:
            raise RuntimeError("this SimDevice has been started already; make a new one.")
        src = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (src, env.get("PYTHONPATH")) if p)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, json.dumps(self._config)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
            start_new_session=True)
        try:
            self.port = self._read_reply(_START_TIMEOUT)["port"]
        except RuntimeError:
            self._proc.kill()
            self._proc.wait()
            raise
        return self

    def close(self) -> None:
        proc = self._proc
        if proc is None or self._final is not None:
            return
        try:
            self._final = self._ask("stop")
        except RuntimeError as e:  # what it did is lost with it: say so when asked
            self._final = {"error": str(e)}
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for f in (proc.stdin, proc.stdout, proc.stderr):
            with contextlib.suppress(OSError):  # a request left in a dead pipe's buffer
                f.close()

    def __enter__(self) -> SimDevice:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()

    # -- what the device did
    @property
    def sent(self) -> list[P.Telemetry]:
        return [P.Telemetry(*f) for f in self._kept("sent")]

    @property
    def applied(self) -> list[tuple[int, float]]:
        return [(int(k), u) for k, u in self._kept("applied")]

    @property
    def command(self) -> float:
        return self._state("state")["command"]

    @property
    def streaming(self) -> bool:
        return self._state("state")["streaming"]

    @property
    def paused(self) -> tuple[int, float]:
        """(how many times, wall seconds in all) the device's clocks stood still while
        streaming, its process having fallen over 20 ms behind the wall clock (a rig's
        microcontroller never does)."""
        n, s = self._state("state")["paused"]
        return int(n), float(s)

    def _kept(self, name: str) -> list:
        if not self._config["keep"]:
            raise RuntimeError(f"this SimDevice keeps no record: `{name}` needs `keep=True`.")
        return self._state()[name]

    def _state(self, what: str = "all") -> dict:
        if self._final is not None:
            if "error" in self._final:
                raise RuntimeError(self._final["error"])
            return self._final
        if self._proc is None:
            raise RuntimeError("the SimDevice has not been started: use `with SimDevice() as "
                               "dev:` or call `start()`.")
        return self._ask(what)

    # -- the control pipe: one request line, one JSON reply line
    def _ask(self, what: str) -> dict:
        try:
            self._proc.stdin.write(what.encode() + b"\n")
            self._proc.stdin.flush()
        except OSError as e:
            why = f"the simulated rig's process has ended ({e}){self._stderr()}"
            raise RuntimeError(why) from e
        return self._read_reply(_REPLY_TIMEOUT)

    def _read_reply(self, timeout: float) -> dict:
        out, deadline, fd = bytearray(), time.monotonic() + timeout, self._proc.stdout.fileno()
        while not out.endswith(b"\n"):
            left = deadline - time.monotonic()
            ready = select.select([fd], [], [], max(left, 0.0))[0] if left > 0 else []
            chunk = os.read(fd, 1 << 20) if ready else b""
            if not chunk:
                why = "no reply in time" if not ready else "its process ended"
                raise RuntimeError(f"the simulated rig failed: {why}{self._stderr()}")
            out += chunk
        return json.loads(out)

    def _stderr(self) -> str:
        if self._proc.poll() is None:
            return ""
        err = self._proc.stderr.read().decode(errors="replace").strip()
        return f":\n{err}" if err else ""


_START_TIMEOUT = 30.0  # a fresh interpreter on a loaded machine
#: The child process's program: `serve` with the configuration it is given.
_CHILD = ("import sys; from sysid_jax._rig.simdevice import serve; "
          "sys.exit(serve(sys.argv[1]))")
_PAUSE = 0.02  # [s wall] how far the firmware loop may fall behind the wall clock
_REPLY_TIMEOUT = 10.0
_BACKLOG = 1 << 20  # [bytes] frames kept for a host that does not read (55 s at 1 kHz)


@no_type_check  # the real-time path: no per-call checks
class _Firmware:
    """The firmware's loop on the master side of a pseudo-terminal (in the child process)."""

    def __init__(self, theta, rate, cpr, speed, limit, corrupt, drop, disconnect, seed,
                 watchdog, keep):
        self.theta, self.rate, self.cpr, self.speed = tuple(theta), rate, cpr, speed
        self.limit, self.corrupt, self.disconnect = limit, corrupt, disconnect
        self.drop = None if drop is None else tuple(drop)
        self.watchdog, self.keep = watchdog, keep
        self.batch = 4  # ticks per write at most (a real firmware sends one frame per tick)
        self._rng = random.Random(seed)
        self._master, slave = os.openpty()
        tty.setraw(slave)  # no line discipline: binary frames pass untouched
        os.set_blocking(self._master, False)  # the loop never waits on a host that is not reading
        self.port = os.ttyname(slave)
        self._slave = slave  # kept open so the pty survives the host closing and reopening
        self.sent = []  # every telemetry frame written intact: what the host may record
        self.applied = []  # (tick, volts) actually applied, for tests
        self.command, self.streaming = 0.0, False  # the last command, and whether streaming
        self.paused, self.pauses = 0.0, 0  # wall seconds (and times) the clocks stood still
        self._requests = b""

    def state(self, what: str = "all") -> dict:
        out = {"command": self.command, "streaming": self.streaming,
               "paused": [self.pauses, self.paused]}
        if what != "state" and self.keep:
            out["sent"] = [[f.seq, f.t_us, f.enc1, f.enc2, f.mv, f.flags] for f in self.sent]
            out["applied"] = self.applied
        return out

    def serve(self, control: int) -> None:
        """Run the loop, answering the host's requests on `control`, until "stop" or the
        end of the pipe (after a `disconnect` fault, only the requests)."""
        if self.run(control):
            return
        while True:
            ready = select.select([control], [], [])[0]
            if ready and self._answer(control):
                return

    def _answer(self, control: int) -> bool:
        """Answer the complete request lines waiting on `control`; whether to stop."""
        chunk = os.read(control, 4096)
        if not chunk:  # the host is gone
            return True
        self._requests += chunk
        while b"\n" in self._requests:
            line, self._requests = self._requests.split(b"\n", 1)
            what = line.decode().strip()
            reply = (json.dumps(self.state(what)) + "\n").encode()
            while reply:
                reply = reply[os.write(1, reply):]
            if what == "stop":
                return True
        return False

    def run(self, control: int | None = None) -> bool:
        """The firmware loop; True when the host asked it to stop (or went away), False
        after a `disconnect` fault."""
        parser = P.FrameParser(accept=frozenset({P.SET_VOLTAGE, P.SCHEDULE, P.START, P.STOP,
                                                 P.GET_INFO}))
        queue = [(-1, 0)] * 256  # SCHEDULE slots by seq & 0xFF: (seq, mV)
        y = (0.0, math.pi, 0.0, 0.0)
        step = 2 * math.pi / self.cpr
        clock0 = 0xFFFFFFFF - 2_000_000  # wraps early in a recording
        streaming, tick, wall0, cmd, last_cmd, tripped = False, 0, 0.0, 0.0, 0.0, False
        h = 1.0 / self.rate
        fd = self._master
        watch = [fd] if control is None else [fd, control]
        pending = bytearray()  # frames the host has not taken yet (writes never block)
        while True:
            # A microcontroller is never descheduled; this process is, on a loaded machine,
            # and then falls behind the wall clock. Behind by more than `_PAUSE`, the
            # device's clocks -- its tick and its watchdog -- stand still for the rest,
            # instead of racing through the missed ticks afterwards faster than any host
            # schedules them (late ticks no rig would have).
            lag = time.perf_counter() - wall0 - tick / (self.speed * self.rate)
            if streaming and lag > _PAUSE:
                wall0, last_cmd = wall0 + lag - _PAUSE, last_cmd + lag - _PAUSE
                self.paused, self.pauses = self.paused + lag - _PAUSE, self.pauses + 1
                lag = _PAUSE
            try:
                behind = streaming and lag > 0  # the tick is due
                # Idle (not streaming), nothing is due until a command arrives.
                wait = 0.0 if behind else 0.0005 if streaming else 0.05
                ready, _, _ = select.select(watch, [fd] if pending else [], [], wait)
                if control in ready and self._answer(control):
                    return True
                data = os.read(fd, 4096) if fd in ready else b""
            except OSError:  # the host closed its side
                data = b""
                time.sleep(0.01)
            out = bytearray()
            for kind, payload in parser.feed(data):
                if kind == P.SET_VOLTAGE:
                    cmd = int.from_bytes(payload, "little", signed=True) / 1000
                    queue = [(-1, 0)] * 256  # no scheduled slot overrides it
                elif kind == P.SCHEDULE:
                    mv_s, seq_s = int.from_bytes(payload[:2], "little", signed=True), \
                        int.from_bytes(payload[2:], "little")
                    queue[seq_s & 0xFF] = (seq_s, mv_s)
                elif kind == P.START:
                    streaming, tick, wall0, cmd, tripped = True, 0, time.perf_counter(), 0.0, False
                    queue = [(-1, 0)] * 256
                elif kind == P.STOP:
                    streaming, cmd, tripped = False, 0.0, False
                    queue = [(-1, 0)] * 256
                elif kind == P.GET_INFO:
                    out += P.Info(P.PROTOCOL_VERSION, self.rate, self.cpr, self.cpr,
                                  int(self.limit * 1000), 0, 0).encode()
                last_cmd = time.perf_counter()  # every valid command restarts the watchdog
            self.command, self.streaming = cmd, streaming
            if streaming:
                due = min(int((time.perf_counter() - wall0) * self.speed * self.rate) + 1,
                          tick + self.batch)  # small batches: the host's commands get in
                while tick < due:
                    t = tick * h
                    if self.disconnect is not None and t >= self.disconnect:
                        with contextlib.suppress(OSError):
                            os.write(fd, bytes(pending + out))
                        # Let the host read what is already on the wire: a pulled cable loses
                        # the bytes in flight, but the test asks about frames that arrived.
                        time.sleep(0.3)
                        os.close(fd)
                        self._master = -1
                        return False
                    flags = 0
                    seq = tick & 0xFFFF
                    if queue[seq & 0xFF][0] == seq:
                        cmd = queue[seq & 0xFF][1] / 1000
                    u = cmd
                    # The watchdog latches: 0 V from its first trip until START or STOP.
                    tripped = tripped or time.perf_counter() - last_cmd > self.watchdog
                    if tripped:
                        u, flags = 0.0, P.FLAG_WATCHDOG
                    if abs(u) > self.limit:
                        u, flags = math.copysign(self.limit, u), flags | P.FLAG_LIMITED
                    mv = int(round(u * 1000))
                    u = mv / 1000  # the DAC/PWM resolution: what is applied is what is reported
                    e1 = round(y[0] / step) & 0xFFFF
                    e2 = round((y[1] - math.pi) / step) & 0xFFFF
                    frame = P.Telemetry(seq,
                                        (clock0 + round(t * 1e6)) & 0xFFFFFFFF, e1, e2, mv, flags)
                    raw = frame.encode()
                    dropped = self.drop is not None and self.drop[0] <= t < sum(self.drop)
                    if not dropped:
                        if self.corrupt and self._rng.random() < self.corrupt:
                            i = self._rng.randrange(2, len(raw))
                            raw = raw[:i] + bytes([raw[i] ^ self._rng.randrange(1, 256)]) \
                                + raw[i + 1:]
                        elif self.keep:
                            self.sent.append(frame)
                        out += raw
                    if self.keep:
                        self.applied.append((tick, u))
                    y = rk4_step(self.theta, y, u, h / 2)
                    y = rk4_step(self.theta, y, u, h / 2)
                    tick += 1
            if len(pending) < _BACKLOG:  # else lost, as when a USB buffer overflows
                pending += out
            if pending:
                try:
                    del pending[:os.write(fd, pending)]
                except BlockingIOError:  # the host is not reading: keep them
                    pass
                except OSError:
                    pending.clear()
                    time.sleep(0.01)


def serve(config: str) -> int:
    """Run the firmware of `SimDevice`'s child process: `config` is its settings as JSON; it
    prints the port as JSON and answers requests on its standard input until they end."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the host handles Ctrl-C, then stops us
    firmware = _Firmware(**json.loads(config))
    os.write(1, (json.dumps({"port": firmware.port}) + "\n").encode())
    firmware.serve(0)
    return 0
