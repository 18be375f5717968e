"""Physical and signal defaults shared by every package (docs/architecture.md, "Physical
defaults", gives the reason for each).

Plain module constants (immutable values, no mutable globals). Sources:
Serussi et al. 2024 (arXiv 2402.17289) and its public code EARS_code, as summarized in
docs/architecture.md. Change one only with the reason written next to it.
"""

import math

FS = 12_000
"""fs: audio sample rate [Hz]. The perturbation band reaches 2 kHz; ~12 000-sample windows."""

SAMPLES_PER_REV = 512
"""Samples per rotor revolution; a phase shift of j samples is then an integer."""

REV_RATE = FS / SAMPLES_PER_REV
"""Rotor revolution rate [rev/s] = 23.4375 (1406.25 RPM; the base work used ~1408 RPM)."""

OMEGA = 2.0 * math.pi * REV_RATE
"""Nominal rotor angular speed Ω [rad/s]."""

NBLADE = 2
"""Blades per rotor (18-inch two-blade rotor); blade-passing frequency = NBLADE * REV_RATE."""

BPF = NBLADE * REV_RATE
"""Blade-passing frequency [Hz] = 46.875."""

REVS_PER_PERIOD = 8
"""Modulation period in revolutions (base work)."""

P = REVS_PER_PERIOD * SAMPLES_PER_REV
"""P: modulation period [samples] = 4096."""

WINDOW = 3 * P
"""Localizer window [samples] = 12 288 (the paper's ~12 000 timesteps)."""

NROTOR = 4
"""Number of rotors."""

HUB_OFFSET = 0.3429
"""Rotor hub offset from the body centre along x and y [m] (13.5 in)."""

HUB_POSITIONS = (
    (+HUB_OFFSET, +HUB_OFFSET),
    (+HUB_OFFSET, -HUB_OFFSET),
    (-HUB_OFFSET, +HUB_OFFSET),
    (-HUB_OFFSET, -HUB_OFFSET),
)
"""Rotor hub positions in the body frame [m] (nrotor, 2). Rotors 0 and 3 are diagonal."""

ROTOR_SPIN = (+1, -1, -1, +1)
"""Spin sign s_i per rotor (+1 = counter-clockwise seen from above). Rotors 0 and 3 spin
opposite to 1 and 2, so diagonal rotors turn the same way and the reaction torques cancel."""

ROTOR_RADIUS = 0.2286
"""Rotor blade tip radius [m] (18-inch diameter)."""

NMIC = 8
"""Number of microphones on the ring."""

MIC_RADIUS = 0.9144
"""Microphone ring radius around the drone centre [m] (36 in), in the rotor plane."""

C_SOUND = 343.0
"""c: speed of sound [m/s]."""

FLIGHT_HEIGHT = 1.5
"""Default flight height above the floor [m] (base work's room)."""

NMOD = 10
"""Number of sine-basis terms τ = 1..NMOD of the phase modulation per rotor."""
