"""An emulator of the HIL API calls that the rig driver makes, driven by the plant model.

:class:`Card` is the emulated card: two encoder inputs and two analog outputs wired to a
:class:`heli_sim.plant.Plant` (config/quanser.yaml's model: amplifiers, stops), with

* **stepping on reads**: every ``read_encoder`` after the first advances the plant one
  control period with the outputs as last written (zero-order hold, the plant's integrator
  and substeps), then returns the counts: the driver's loop paces the emulated rig, in
  lockstep and in real time alike;
* **quantised counts**: ``round(sign * (angle - rest) / (2 pi / counts_per_rev))`` with the
  counts set to 0 (``set_encoder_counts``) at the rest pose, the plant's initial state;
* **saturated outputs**: the amplifier limits of the plant;
* **the watchdog's semantics**: once started, a watchdog not reloaded within its period
  expires, the outputs go to their expiration state, and writes are refused until
  ``watchdog_clear``; a thread of the card's process watches it, so a driver process that
  dies (SIGKILL) leaves the outputs at the expiration state within the period.  The thread
  sleeps until the watchdog is due (a reload moves the due time, it wakes nobody): it costs
  the driver's loop one wake-up per period, not one per sample.

Every call that sets the outputs is logged in :attr:`Card.events` with the sample index
(reads so far) and the wall time, for tests that check what the card last received and when;
the newest :data:`EVENTS_KEPT` are kept, so that an emulated rig run for hours does not grow
without bound (:attr:`Card.logged` counts them all).

:class:`EmulatedHIL` has the calls of ``quanser.hardware.HIL`` on a card of this process;
:class:`CardServer` serves a card to another process over a Unix socket and
:func:`remote_hil` gives that process an HIL class that talks to it (a test holds the card
while it SIGKILLs the driver).
"""

from __future__ import annotations

import json
import os
import socket
import socketserver
import threading
import time
from collections import deque
from typing import Any, NamedTuple

import numpy as np

from heli_sim.plant import Plant


#: How many of the newest output changes a card keeps (a write per sample: minutes at 1 kHz).
EVENTS_KEPT = 200_000


class HILError(RuntimeError):
    """A refused call (as ``quanser.hardware.HILError``): a write while the watchdog has expired."""


class Event(NamedTuple):
    """One change of the outputs: ``kind`` write | expired | closed | opened; the volts
    the amplifiers receive after it; ``sample``: reads so far; ``wall``: time.monotonic()."""

    kind: str
    sample: int
    wall: float
    volts: tuple[float, float]


class Card:
    """The emulated card and its rig.  Thread-safe (the watchdog thread, a server's clients).

    Each :meth:`read_encoder` after the first advances the rig by one control period with the
    voltages last written held.  The HIL calls raise :class:`HILError` where the card would
    refuse them: on a card not open, a write while the watchdog has expired, a call named in
    :attr:`failing`.

    Parameters
    ----------
    plant : heli_sim.plant.Plant
        The rig's model: its control rate, substeps, initial state (the rest position),
        encoder counts (Quanser's without quantisation) and amplifier limits.
    sign : sequence of float, length 2
        Encoder count direction [pitch, yaw].
    """

    def __init__(self, plant: Plant, sign=(1.0, 1.0)):
        self.plant = plant
        self.h = 1.0 / plant.control_rate_hz
        self.substeps = plant.substeps()
        self.x = plant.x0.copy()
        self.rest = plant.x0[:2].copy()
        self.sign = np.asarray(sign, dtype=float)
        counts = plant.encoder_counts if plant.encoder_counts is not None else (4096.0, 8192.0)
        self.q = 2.0 * np.pi / np.asarray(counts, dtype=float)
        self.offset = np.zeros(2)
        self.volts = np.zeros(2)
        #: The amplifiers' limits [V] as plain floats (the plant's voltage_limit_v), None: none.
        self._vlim = None if plant.voltage_limit_v is None else np.asarray(plant.voltage_limit_v, dtype=float).tolist()
        self.reads = 0
        self.is_open = False
        self.opened = 0
        self.closed = 0
        self.events: deque[Event] = deque(maxlen=EVENTS_KEPT)
        #: Output changes logged so far, the ones no longer kept included.
        self.logged = 0
        self.watchdog_period: float | None = None
        self.watchdog_due = 0.0
        self.expired = False
        self.expiration = np.zeros(2)
        #: HIL calls that fail from now on (a card unplugged, a driver error path under test).
        self.failing: set[str] = set()
        self._lock = threading.RLock()
        self._due = threading.Condition(self._lock)  # the watchdog thread's sleep
        self._stopped = False
        #: How often the watchdog thread has woken up to look at the watchdog.
        self.watch_wakeups = 0
        self._thread = threading.Thread(target=self._watch, name="card-watchdog", daemon=True)
        self._thread.start()

    # -- what a test reads ------------------------------------------------------------
    def last(self) -> Event | None:
        """The latest change of the outputs, or None."""
        with self._lock:
            return self.events[-1] if self.events else None

    def writes(self, since: int = 0) -> list[Event]:
        """The changes of the outputs from the ``since``-th logged on (0: the first), oldest
        first, as far as they are kept (a copy)."""
        with self._lock:
            first = self.logged - len(self.events)  # the index of the oldest one kept
            return list(self.events)[max(0, since - first):]

    # -- the rig -----------------------------------------------------------------------
    def _log(self, kind: str) -> None:
        self.events.append(Event(kind, self.reads, time.monotonic(), tuple(self.volts.tolist())))
        self.logged += 1

    def _watch(self) -> None:
        with self._due:
            while not self._stopped:
                if self.watchdog_period is None or self.expired:
                    self._due.wait()  # until watchdog_start, watchdog_clear or shutdown
                    self.watch_wakeups += 1
                    continue
                left = self.watchdog_due - time.monotonic()
                if left > 0:
                    self._due.wait(left)  # a reload meanwhile moves the due time: look again
                    self.watch_wakeups += 1
                    continue
                self.expired = True
                self.volts = self.expiration.copy()
                self._log("expired")

    def shutdown(self) -> None:
        """Stop the watchdog thread."""
        with self._due:
            self._stopped = True
            self._due.notify_all()
        self._thread.join(timeout=1.0)

    # -- the HIL calls (channels [pitch, yaw] as 0, 1) ----------------------------------------
    def open(self, card_type: str, card_id: str) -> None:
        with self._lock:
            self.is_open = True
            self.opened += 1
            self._log("opened")

    def set_encoder_counts(self, channels, n, buffer) -> None:
        with self._lock:
            for i, c in enumerate(list(channels)[:n]):
                self.offset[c] = self._raw()[c] - int(buffer[i])

    def _raw(self) -> list[int]:
        # plain floats (two of them, at every read); round() rounds half to even, as np.round
        return [round(s * (x - r) / q) for s, x, r, q in
                zip(self.sign.tolist(), self.x[:2].tolist(), self.rest.tolist(), self.q.tolist())]

    def read_encoder(self, channels, n, buffer) -> None:
        with self._lock:
            self._need_open()
            if "read_encoder" in self.failing:
                raise HILError("read_encoder failed (the card does not answer)")
            if self.reads:
                self.x = self.plant.advance(self.x, self.volts.copy(), 0.0, self.h, self.substeps)
            self.reads += 1
            raw, offset = self._raw(), self.offset.tolist()
            for i, c in enumerate(np.asarray(channels).tolist()[:n]):
                buffer[i] = int(raw[c] - offset[c])

    def write_analog(self, channels, n, buffer) -> None:
        with self._lock:
            self._need_open()
            if self.expired:
                raise HILError("the watchdog has expired: outputs are in their expiration state until "
                               "watchdog_clear")
            v = self.volts.tolist()
            for i, c in enumerate(np.asarray(channels).tolist()[:n]):
                v[c] = float(buffer[i])
            if self._vlim is not None:  # the amplifiers' saturation (Plant.applied_voltage, on two floats)
                v = [min(max(x, -a), a) for x, a in zip(v, self._vlim)]
            self.volts = np.array(v)
            self._log("write")

    def watchdog_set_analog_expiration_state(self, channels, n, buffer) -> None:
        with self._lock:
            for i, c in enumerate(list(channels)[:n]):
                self.expiration[c] = float(buffer[i])

    def watchdog_start(self, timeout: float) -> None:
        with self._lock:
            self.watchdog_period = float(timeout)
            self.watchdog_due = time.monotonic() + self.watchdog_period
            self.expired = False
            self._due.notify_all()

    def watchdog_reload(self) -> bool:
        with self._lock:
            if self.watchdog_period is None or self.expired:
                return False
            self.watchdog_due = time.monotonic() + self.watchdog_period
            return True

    def watchdog_is_expired(self) -> bool:
        with self._lock:
            return self.expired

    def watchdog_clear(self) -> None:
        with self._lock:
            self.expired = False
            if self.watchdog_period is not None:
                self.watchdog_due = time.monotonic() + self.watchdog_period
            self._due.notify_all()

    def watchdog_stop(self) -> None:
        with self._lock:
            self.watchdog_period = None
            self.expired = False

    def close(self) -> None:
        with self._lock:
            self.is_open = False
            self.closed += 1
            self._log("closed")

    def _need_open(self) -> None:
        if not self.is_open:
            raise HILError("the card is not open")


#: The HIL calls a client may make on a served card.
CALLS = ("open", "set_encoder_counts", "read_encoder", "write_analog", "watchdog_set_analog_expiration_state",
         "watchdog_start", "watchdog_reload", "watchdog_is_expired", "watchdog_clear", "watchdog_stop", "close")


class EmulatedHIL:
    """``quanser.hardware.HIL``'s calls on :attr:`card` (set by :func:`hil_class`)."""

    card: Card

    def __getattr__(self, name: str) -> Any:
        if name in CALLS:
            return getattr(self.card, name)
        raise AttributeError(name)


def hil_class(card: Card) -> type:
    """An HIL class whose instances are ``card``."""
    return type("EmulatedHIL", (EmulatedHIL,), {"card": card})


# -- a card served to another process ---------------------------------------------------------
class CardServer:
    """Serve ``card`` on the Unix socket ``path``: one JSON line per call, one per answer.

    A refused call is answered with its error, which :class:`RemoteHIL` raises as
    :class:`HILError`.  An existing file at ``path`` is replaced.
    """

    def __init__(self, card: Card, path: str):
        self.card, self.path = card, path
        card_ = card

        class Handler(socketserver.StreamRequestHandler):
            def handle(self):
                for line in self.rfile:
                    req = json.loads(line)
                    name, args = req["call"], req["args"]
                    try:
                        if name not in CALLS:
                            raise HILError(f"unknown call {name!r}")
                        if name == "read_encoder":
                            buf = np.zeros(args[1], dtype=np.int64)
                            card_.read_encoder(args[0], args[1], buf)
                            out = {"buffer": buf.tolist()}
                        else:
                            out = {"result": getattr(card_, name)(*args)}
                    except Exception as exc:  # noqa: BLE001 - answered to the client
                        out = {"error": str(exc)}
                    self.wfile.write((json.dumps(out) + "\n").encode())

        if os.path.exists(path):
            os.unlink(path)
        self.server = socketserver.ThreadingUnixStreamServer(path, Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, name="card-server", daemon=True)
        self.thread.start()

    def close(self) -> None:
        """Stop serving and remove the socket."""
        self.server.shutdown()
        self.server.server_close()
        try:
            os.unlink(self.path)
        except OSError:
            pass


class RemoteHIL:
    """The HIL calls on the card that a :class:`CardServer` serves at :attr:`path`."""

    path: str

    def __init__(self):
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.connect(self.path)
        self._file = self._sock.makefile("rwb")

    def _call(self, name: str, *args):
        self._file.write((json.dumps({"call": name, "args": args}) + "\n").encode())
        self._file.flush()
        out = json.loads(self._file.readline())
        if "error" in out:
            raise HILError(out["error"])
        return out

    def read_encoder(self, channels, n, buffer) -> None:
        buffer[:n] = self._call("read_encoder", [int(c) for c in channels], int(n))["buffer"]

    def __getattr__(self, name: str) -> Any:
        if name not in CALLS:
            raise AttributeError(name)

        def call(*args):
            plain = [a.tolist() if isinstance(a, np.ndarray) else a for a in args]
            return self._call(name, *plain).get("result")

        return call


def remote_hil(path: str) -> type:
    """An HIL class whose instances talk to the card served at ``path``."""
    return type("RemoteHIL", (RemoteHIL,), {"path": path})
