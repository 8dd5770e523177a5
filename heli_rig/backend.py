"""The card behind the rig driver: open, read encoder counts, write volts, the watchdog, close.

:class:`HilBackend` is written against Quanser's HIL API (``quanser.hardware.HIL``: ``open``,
``read_encoder``, ``write_analog``, ``set_encoder_counts``, the ``watchdog_*`` calls and
``close``).  Backend ``quanser_hil`` hands it the real ``HIL`` class, imported only when the
backend is opened (:func:`load_quanser_hil`); backend ``emulated`` hands it the emulator's
class (:mod:`heli_rig.emulator`), so that the code that talks to a card is the code tested.

:class:`Encoders` turns counts into angles (the zeroing: counts 0 is the rest angle) and
estimates the rates with the filtered derivative the plant model uses
(:func:`heli_sim.kernels.estimate_rates_into`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from heli_common.errors import ConfigError
from heli_sim import kernels

#: The Python package of Quanser's HIL API and where it comes from (not PyPI).
QUANSER_PACKAGE = "quanser.hardware"
QUANSER_SOURCE = ("Quanser's Python API, installed with the Quanser SDK or QUARC "
                  "(https://github.com/quanser/quanser_sdk_linux); it is not on PyPI")
BACKENDS = ("emulated", "quanser_hil")


class BackendUnavailable(ConfigError):
    """The backend's package cannot be imported (exit status 2 in the node)."""


def load_quanser_hil(key: str = "backend") -> type:
    """``quanser.hardware.HIL``, imported now.

    Parameters
    ----------
    key : str
        The parameter that chose the backend, for the message.

    Returns
    -------
    type
        The HIL class.

    Raises
    ------
    BackendUnavailable
        The package is not installed; one line naming it and where it comes from.
    """
    try:
        from quanser.hardware import HIL  # type: ignore[import-not-found]
    except ImportError:
        raise BackendUnavailable(f"{key}: quanser_hil needs the Python package {QUANSER_PACKAGE}, which is not "
                                 f"installed ({QUANSER_SOURCE}); backend emulated runs without it") from None
    return HIL


@dataclass
class ChannelMap:
    """Which card channels the rig is wired to, [pitch, yaw] each (docs/rig.md)."""

    encoder: tuple[int, int] = (0, 1)
    analog: tuple[int, int] = (0, 1)


@dataclass
class HilBackend:
    """One card through the HIL API.

    The card's own errors (``HILError`` of ``quanser.hardware`` or of :mod:`heli_rig.emulator`)
    pass through every method.

    Parameters
    ----------
    hil_class : callable
        Makes the card object: ``HIL``, or an emulator's class with the same calls.
    card_type, card_id : str
        As ``HIL.open`` takes them.
    channels : ChannelMap
        The card channels the rig is wired to.
    """

    hil_class: Callable[[], Any]
    card_type: str = "q2_usb"
    card_id: str = "0"
    channels: ChannelMap = field(default_factory=ChannelMap)
    card: Any = None
    #: The watchdog has been started (:meth:`arm_watchdog`).
    watchdog_armed: bool = False

    def open(self) -> None:
        """Open the card, set the encoder counts to 0 (the rig at rest) and 0 V on the outputs."""
        card = self.hil_class()
        card.open(self.card_type, self.card_id)
        self.card = card
        self._enc = np.array(self.channels.encoder, dtype=np.uint32)
        self._ao = np.array(self.channels.analog, dtype=np.uint32)
        self._counts = np.zeros(2, dtype=np.int32)
        self._volts = np.zeros(2, dtype=np.float64)
        card.set_encoder_counts(self._enc, 2, np.zeros(2, dtype=np.int32))
        self.write_volts(np.zeros(2))

    @property
    def is_open(self) -> bool:
        """Opened and not closed since."""
        return self.card is not None

    def read_counts(self) -> np.ndarray:
        """The encoder counts [pitch, yaw].

        Returns
        -------
        numpy.ndarray of int32, shape (2,)
            A new array.
        """
        self.card.read_encoder(self._enc, 2, self._counts)
        return self._counts.copy()

    def write_volts(self, volts: Sequence[float]) -> None:
        """Write the motor voltages.

        Parameters
        ----------
        volts : sequence of float, length 2
            [pitch, yaw] [V], as the amplifiers are to receive them (no limit applied).
        """
        self._volts[:] = volts
        self.card.write_analog(self._ao, 2, self._volts)

    def arm_watchdog(self, period_s: float) -> None:
        """Start the card's watchdog: 0 V on the outputs if it is not reloaded in time.

        Parameters
        ----------
        period_s : float
            The watchdog's timeout [s].
        """
        self.card.watchdog_set_analog_expiration_state(self._ao, 2, np.zeros(2, dtype=np.float64))
        self.card.watchdog_start(float(period_s))
        self.watchdog_armed = True

    def reload_watchdog(self) -> bool:
        """Reload the watchdog; False if it had expired (the outputs are at 0 V).  True while
        it has not been started: nothing can have expired."""
        return bool(self.card.watchdog_reload()) if self.watchdog_armed else True

    def watchdog_expired(self) -> bool:
        """The watchdog has expired (the outputs are in their expiration state, 0 V); False
        while it has not been started.  Asked after a refused write: a process stopped between
        a reload and its write finds the watchdog expired, which is a stall, not a card fault."""
        return bool(self.card.watchdog_is_expired()) if self.watchdog_armed else False

    def close(self) -> None:
        """0 V, watchdog stopped, card closed; idempotent.

        Raises
        ------
        Exception
            The first error of the three steps, each tried even if one fails.
        """
        card, self.card = self.card, None
        self.watchdog_armed = False
        if card is None:
            return
        errors = []

        def zero() -> None:
            try:
                card.write_analog(self._ao, 2, np.zeros(2, dtype=np.float64))
            except Exception:  # an expired watchdog refuses writes until it is cleared
                card.watchdog_clear()
                card.write_analog(self._ao, 2, np.zeros(2, dtype=np.float64))

        for call in (zero, card.watchdog_stop, card.close):
            try:
                call()
            except Exception as exc:  # noqa: BLE001 - the card must still be closed
                errors.append(exc)
        if errors:
            raise errors[0]


@dataclass
class Encoders:
    """Angles from counts and rates from the angles, as the plant model measures them.

    ``angle = rest + sign * counts * 2 pi / counts_per_rev``: the counts are set to 0 with the
    rig at rest (pitch on its lower stop, yaw where it stands), which then reads ``rest``.
    ``rate``: :meth:`heli_sim.plant.Plant.rate_args` (``[0, 0, 0]``: rates by difference)."""

    counts_per_rev: np.ndarray
    rest: np.ndarray
    sign: np.ndarray
    rate: np.ndarray
    h: float
    _m: np.ndarray | None = None
    _angle: tuple | None = None

    def measure(self, counts: np.ndarray) -> np.ndarray:
        """The measurement of one sample (advances the rate estimator).

        Parameters
        ----------
        counts : numpy.ndarray, shape (2,)
            Encoder counts [pitch, yaw].

        Returns
        -------
        numpy.ndarray, shape (4,)
            ``[theta, psi, theta', psi']`` [rad, rad/s].
        """
        if self._angle is None:  # per axis (rest, sign, 2 pi / counts_per_rev), as plain floats
            self._angle = tuple(zip(np.asarray(self.rest, dtype=float).tolist(),
                                    np.asarray(self.sign, dtype=float).tolist(),
                                    (2.0 * np.pi / np.asarray(self.counts_per_rev, dtype=float)).tolist()))
        y = np.empty(4)
        y[:2] = [r + s * c * q for (r, s, q), c in zip(self._angle, np.asarray(counts, dtype=float).tolist())]
        if self._m is None:
            self._m = np.empty(kernels.N_MEAS)
            kernels.init_measurement_into(np.zeros(2), np.concatenate([y[:2], [0.0, 0.0]]), self._m)
        if self.rate[0] > 0:
            kernels.estimate_rates_into(self.rate, y, self._m)
        else:  # no filter configured: the backward difference
            y[2:] = (y[:2] - self._m[:2]) / self.h
            self._m[:2] = y[:2]
        return y
