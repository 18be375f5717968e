"""Position sensors for the tracking controller: ground truth, ground truth with noise,
latency and a fix rate, or any callable (later, the acoustic localizer, one fix per window).

A sensor is asked once per control step with the true state and answers with a
`Measurement` when a new fix is available, or None. Sensors are stateful (queues, RNG), so
an episode takes a fresh one via `reset(seed)`.
"""

from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """One position fix."""

    pos: np.ndarray
    """pos: measured position [m] (3,)."""
    vel: np.ndarray | None = None
    """vel: measured velocity [m/s] (3,), or None when the sensor gives position only."""
    time: float | None = None
    """time: when the drone was where the fix says [s] (None: now); a latency-aware
    estimator compares the fix with its own estimate of that time."""


class Sensor(ABC):
    """Base class: `measure(t, pos, vel) -> Measurement | None`."""

    name = "sensor"

    def reset(self, seed: int = 0) -> None:  # noqa: B027 (optional hook: stateless sensors keep it)
        """Forget queued fixes and reseed; called at the start of each episode."""

    @abstractmethod
    def measure(self, t: float, pos: np.ndarray, vel: np.ndarray) -> Measurement | None:
        """A fix for time t [s] from the true position and velocity, or None (no fix)."""

    def describe(self) -> dict:
        """JSON-serializable description (saved in the episode summary)."""
        return {"type": self.name}


class GroundTruthSensor(Sensor):
    """The true position and velocity at every control step."""

    name = "truth"

    def measure(self, t, pos, vel):
        return Measurement(np.array(pos, dtype=float), np.array(vel, dtype=float))


class NoisySensor(Sensor):
    """Ground-truth position with white Gaussian noise, a fixed latency and a fix rate.

    A fix of the position at time t (plus noise) becomes available at t + latency; fixes are
    taken every 1/rate seconds. Velocity is not reported (the controller estimates it).
    """

    name = "noisy"

    def __init__(self, noise: float = 0.01, latency: float = 0.0, rate: float = 50.0):
        # Upper bounds: `noisy:1e300` flew (exit 0) on fixes 1e300 m off.
        for k, v, hi in (("noise", noise, 1e6), ("latency", latency, 3600.0)):
            if not (np.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"sensor {k} must be finite and in [0, {hi:g}], got {v}")
        if not (np.isfinite(rate) and 0 < rate <= 1e6):
            raise ValueError(f"sensor rate must be in (0, 1e6] Hz, got {rate}")
        self.noise, self.latency, self.rate = float(noise), float(latency), float(rate)
        self.reset(0)

    def reset(self, seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._queue: deque = deque()
        self._next = 0.0

    def measure(self, t, pos, vel):
        eps = 1e-9  # fix times are compared after float accumulation of t
        if t + eps >= self._next:
            z = np.array(pos, dtype=float) + self.noise * self._rng.standard_normal(3)
            self._queue.append((t + self.latency, z, t))
            self._next += 1.0 / self.rate
            while self._next <= t + eps:
                self._next += 1.0 / self.rate
        out = None
        while self._queue and self._queue[0][0] <= t + eps:
            _, z, t_meas = self._queue.popleft()
            out = Measurement(z, time=t_meas)
        return out

    def describe(self):
        return {"type": self.name, "noise": self.noise, "latency": self.latency, "rate": self.rate}


class CallableSensor(Sensor):
    """Wraps any callable `fn(t, pos, vel) -> (3,) position | Measurement | None`."""

    name = "callable"

    def __init__(self, fn: Callable, description: str = ""):
        if not callable(fn):
            raise ValueError("CallableSensor needs a callable")
        self.fn, self.description = fn, description or getattr(fn, "__name__", "callable")

    def reset(self, seed: int = 0) -> None:
        if hasattr(self.fn, "reset"):
            self.fn.reset(seed)

    def measure(self, t, pos, vel):
        z = self.fn(t, np.array(pos), np.array(vel))
        if z is None or isinstance(z, Measurement):
            return z
        z = np.asarray(z, dtype=float).reshape(-1)
        if z.shape != (3,) or not np.isfinite(z).all():
            raise ValueError(
                f"sensor {self.description!r} returned {z!r}; expected 3 finite values"
            )
        return Measurement(z)

    def describe(self):
        return {"type": self.name, "description": self.description}


def make_sensor(spec: "str | Sensor | Callable | None") -> Sensor:
    """A sensor from a name ("truth", "noisy", or "noisy:NOISE[:LATENCY[:RATE]]" in m, s, Hz),
    a Sensor, or a callable; None means ground truth."""
    if spec is None:
        return GroundTruthSensor()
    if isinstance(spec, Sensor):
        return spec
    if callable(spec):
        return CallableSensor(spec)
    if isinstance(spec, str):
        parts = spec.strip().lower().split(":")
        if parts[0] == "truth" and len(parts) == 1:
            return GroundTruthSensor()
        if parts[0] == "noisy" and len(parts) <= 4:
            try:
                vals = [float(p) for p in parts[1:]]
            except ValueError:
                raise ValueError(f"bad sensor {spec!r}: use noisy:NOISE[:LATENCY[:RATE]]") from None
            return NoisySensor(*vals)
    raise ValueError(f"unknown sensor {spec!r} (truth, noisy[:NOISE[:LATENCY[:RATE]]])")
