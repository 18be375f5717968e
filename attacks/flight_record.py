"""The defense's shifts executed by the flight core, the sound re-synthesized from the
simulated shaft angles (issue 5: "not by rolling an array").

`FlightRecorder(...)` is a `record(j)` for `attacks.defense`: for a shift j it flies the
schedule advanced by j samples with `dronesim.episode.run_episode` (a feasible transition),
reads the shaft angles the motors REALIZED from the log (`EpisodeLog.shaft_angles_at_fs`),
re-synthesizes one steady-state period of the microphone signals from them at the drone's
pose, adds the speaker's steady perturbation and returns the window. Two modes:

- ``"stand"``: the test stand (`EpisodeConfig(flight_control=False)`): the motors follow
  the schedule alone and the pose is the stand's (fixed); the plain shift
  `schedule.shifted(j)` is kept exactly up to the phase loop's tracking error.
- ``"hover"``: closed-loop hover holding position; a plain collective shift would be undone
  by the position loop (docs/flight.md), so the momentum-neutral shift
  `schedule.shifted(j, neutral=True)` is flown; it lands within a few per cent of j
  (e.g. j = -20 ends near -21 samples), and the pose is the drone's logged mean pose over
  the recorded period.

Every recording is one period P that starts at a sample index n0 that is a multiple of P,
after the transition and `settle` seconds: the schedule's phase at n0 is the one the
steady-state model (`defense.steady_state_record`) assumes at t = 0. The realized shift of
rotor r is read as j + wrap(ψ_r^(j)(n) − ψ_r^(0)(n + j)) / (2π/512) (the flown j = 0
recording is the reference; wrap into one revolution), per sample n of the period.

Latency in drone cycles: each recording costs its transition plus settle plus one period;
`latency_cycles(shifts)` counts them in periods P (the defense module counts one per shift,
the ideal where a shift costs nothing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from dronesim.constants import FLIGHT_HEIGHT, FS, NROTOR, ROTOR_SPIN, SAMPLES_PER_REV, WINDOW, P

RAD_PER_SAMPLE = 2 * np.pi / SAMPLES_PER_REV
"""Shaft angle of one sample at the nominal speed [rad]."""

LINEARIZATION_SAFETY = 2.0
"""Factor on the first-order (in the shift error) bound of the recovered perturbation's
error: the realized-shift errors are ≤ 0.05 sample on the stand, where the second-order
term (2π f ε/fs)²/2 ≤ 1.4e-3 of the first at 2 kHz; 2 also covers the interpolation of
the logged angles (docs/flight.md: ≤ 0.015 sample)."""


class PoseSynth:
    """Steady-state microphone signals of the drone at one fixed pose from one period of
    shaft angles; the room transfer is evaluated once per bin and cached.

    Same model as `acoustics.mics.mic_signals` (source signals from θ by the Warp kernel,
    the bins that carry energy, room transfer, one product per bin, irFFT, tiled)."""

    def __init__(
        self,
        room,
        pose,
        order: int,
        model=None,
        height: float = FLIGHT_HEIGHT,
        energy_fraction: float | None = None,
        device: str = "cpu",
    ):
        from acoustics import propagate
        from acoustics.mics import drone_source_positions, mic_positions

        if model is None:
            from acoustics.sources import load_default_source_model

            model = load_default_source_model()
        self.room, self.order, self.model, self.device = room, int(order), model, device
        self.pose = np.asarray(pose, dtype=np.float64).reshape(3)
        self.src = drone_source_positions(self.pose, model, height)
        self.mic = mic_positions(self.pose, height)
        self.ef = propagate.DEFAULT_ENERGY_FRACTION if energy_fraction is None else energy_fraction
        self._H = np.zeros((self.src.shape[0], self.mic.shape[0], P // 2 + 1), np.complex128)
        self._have = np.zeros(P // 2 + 1, dtype=bool)

    def sources(self, theta: np.ndarray) -> np.ndarray:
        """Source signals (4·nsrc, P) [Pa·m] for one period of signed shaft angles (4, P)."""
        from acoustics.synthesis import source_signals

        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (NROTOR, P):
            raise ValueError(f"theta must be one period (4, {P}), got {theta.shape}")
        return source_signals(theta, self.model, device=self.device)

    def _transfer(self, bins: np.ndarray) -> np.ndarray:
        """H (S, M, len(bins)) at this pose. Computed on the aligned blocks of bins that the
        missing ones touch (`MicSynth`'s canonical blocks, the pose's image set built once):
        each block is a uniform grid, which the fast paths (NUFFT, phasor recurrence) take,
        where the scattered bins of a flown window would take one sincos per image and bin
        (in a neural field's order-26 image sum: 0.57 s against 0.025 s per bin on one CPU
        core, docs/naf.md). A bin's value is then a function of the pose and its block, the
        same as `MicSynth`'s (whose last block, unlike this one, runs past Nyquist)."""
        from acoustics.synth_torch import block_transfer, canonical_bins

        miss = bins[~self._have[bins]]
        if miss.size:
            new = canonical_bins(miss)
            new = new[new <= P // 2]  # the last block runs past Nyquist (a field refuses it)
            self._H[:, :, new] = block_transfer(
                self.room, self.src, self.mic, new, self.order, self.device
            )
            self._have[new] = True
        return self._H[:, :, bins]

    def __call__(
        self, theta: np.ndarray, window: int = WINDOW, rotors=None, x: np.ndarray | None = None
    ) -> np.ndarray:
        """Microphone signals (8, window) [Pa]; `rotors` keeps only those rotors' sources."""
        from acoustics import propagate

        x = self.sources(theta) if x is None else x
        if rotors is not None:
            nsrc = x.shape[0] // NROTOR
            keep = np.zeros(NROTOR, dtype=bool)
            keep[list(rotors)] = True
            x = x * np.repeat(keep, nsrc)[:, None]
        bins = propagate.select_bins(self.sources(theta) if rotors is not None else x, self.ef)
        H = self._transfer(bins)
        return propagate.periodic_mic_signals(x, H, bins, window=window, device=self.device)


def speaker_window(room, speaker, a, b, pose, order: int, n: int = WINDOW, t0: int = 0):
    """The attack speaker's steady perturbation at the microphones of `pose` (8, n) [Pa],
    samples t0..t0+n−1 (attacks.perturbation conventions: a, b basis amplitudes (K,))."""
    from acoustics.mics import mic_positions
    from attacks.perturbation import mic_perturbation, speaker_transfer

    mics = torch.as_tensor(mic_positions(pose, FLIGHT_HEIGHT), dtype=torch.float64)[None]
    spk = torch.as_tensor(np.asarray(speaker, dtype=np.float64).reshape(3))
    with torch.no_grad():
        H = speaker_transfer(room, spk, mics, order)
        at = torch.as_tensor(np.asarray(a, dtype=np.float64))
        bt = None if b is None else torch.as_tensor(np.asarray(b, dtype=np.float64))
        s = mic_perturbation(at, bt, H, n, t0=t0)
    return s[0].numpy()


@dataclass
class RecordInfo:
    """What one flown recording realized."""

    j: int
    """j: commanded shift [samples]."""
    realized: np.ndarray
    """realized: realized shift per rotor and sample of the period [samples] (4, P)."""
    n0: int
    """n0: first recorded sample (a multiple of P) of the episode."""
    duration: float
    """duration: flight time of the recording [s] (transition + settle + one period)."""
    pose: np.ndarray
    """pose: pose the sound was synthesized at [x, y, yaw] (3,)."""
    drift_m: float
    """drift_m: largest distance of the drone from its start during the flight [m]."""


@dataclass
class FlightRecorder:
    """`record(j) -> (8, window)` tensor: the shift j flown by the flight core.

    base: the drone's phase-modulation schedule; sigma: the speaker's steady perturbation
    (8, window) [Pa] at the pose (or None: silence); mode "stand" | "hover"."""

    room: object
    """room: acoustics.rooms.Room (or None: free field)."""
    base: object
    """base: dronesim.schedule.Schedule flown at j = 0 and shifted for j != 0."""
    pose: tuple
    """pose: start pose [x, y, yaw] (3,) [m, m, rad] at FLIGHT_HEIGHT."""
    order: int = 1
    """order: image-source order of the re-synthesis."""
    sigma: np.ndarray | None = None
    """sigma: the speaker's steady perturbation at the mics (8, >= window) [Pa], or None."""
    mode: str = "stand"
    """mode: "stand" (test stand, plain shift) or "hover" (closed loop, neutral shift)."""
    settle: float = 0.1
    """settle: time after the transition before the recorded period starts [s]."""
    t_start: float = 0.05
    """t_start: when the shift's transition begins [s]."""
    dt: float = 0.004
    """dt: physics timestep [s]."""
    window: int = WINDOW
    """window: samples per returned window (the recorded period tiled)."""
    model: object = None
    """model: RotorSourceModel (None: the default)."""
    energy_fraction: float | None = None
    """energy_fraction: bins left out of the re-synthesis (None: the synthesis default
    1e-10, ~1e-5 relative error per recording; 0 keeps every bin: exact comparisons)."""
    phase_control: str = "auto"
    """phase_control: the flight core's rotor control (`EpisodeConfig.phase_control`); with
    phase-locked rotors ("angle", the default for a modulated base) the recordings are
    sampled on the drone's clock (`EpisodeLog.shaft_angles_on_clock`), to which a speaker
    that follows the drone's rotor rate is periodic."""
    transition: str = "neutral"
    """transition: how a hover shift is flown: "neutral" (`schedule.shifted(j, neutral=True)`
    with its default duration, the dither at NEUTRAL_DITHER_FRACTION of Ω) or "fast"
    (`dronesim.feasibility.fast_shift`: the shortest neutral transition the analytic motor
    and thrust-ripple limits allow, the modulation ducked while it lasts). Stand: a plain
    shift either way."""
    records: dict = field(default_factory=dict)
    """records: j -> RecordInfo of every flown recording."""

    def __post_init__(self):
        if self.mode not in ("stand", "hover"):
            raise ValueError(f"mode must be 'stand' or 'hover', got {self.mode!r}")
        if self.transition not in ("neutral", "fast"):
            raise ValueError(f"transition must be 'neutral' or 'fast', got {self.transition!r}")
        self._shift_cache = {}
        if self.sigma is not None:
            s = np.asarray(self.sigma, dtype=np.float64)
            if s.ndim != 2 or s.shape[1] < P:
                raise ValueError(f"sigma must be (8, n >= {P}), got {s.shape}")
            self.sigma = s
        self.synth = PoseSynth(
            self.room, self.pose, self.order, model=self.model, energy_fraction=self.energy_fraction
        )
        self._theta0 = None

    def _schedule(self, j: int):
        if j == 0:
            return self.base
        if self.mode == "hover" and self.transition == "fast":
            if j not in self._shift_cache:
                from dronesim.feasibility import fast_shift

                self._shift_cache[j] = fast_shift(self.base, j, t0=self.t_start)
            return self._shift_cache[j]
        return self.base.shifted(j, t0=self.t_start, neutral=self.mode == "hover")

    def _n0(self, j: int) -> int:
        """First recorded sample for shift j: a multiple of P after the transition and
        `settle` (the j = 0 reference needs n0 >= P so that n0 + j >= 0 for every j)."""
        trans = 0.0 if j == 0 else float(self._schedule(j).duration)
        t_need = (self.t_start if j else 0.0) + trans + self.settle
        return max(int(np.ceil(t_need * FS / P)), 1) * P

    def _fly(self, j: int, n_end: int):
        from dronesim.episode import EpisodeConfig, run_episode

        # + 0.1 s: the drone's clock (on which the recording is sampled) lags real time by
        # a few ms in angle mode
        dur = float(np.ceil((n_end / FS + 0.1) / self.dt) * self.dt)
        x, y, yaw = (float(v) for v in self.pose)
        cfg = EpisodeConfig(
            duration=dur, dt=self.dt, flight_control=self.mode == "hover",
            phase_control=self.phase_control,
        )  # fmt: skip
        log = run_episode(
            self._schedule(j), duration=dur, start=(x, y, FLIGHT_HEIGHT), yaw=yaw, config=cfg
        )
        _, theta = log.shaft_angles_on_clock()
        return log, theta

    def _pose(self, log, n0: int) -> np.ndarray:
        if self.mode == "stand":
            return np.asarray(self.pose, dtype=np.float64)
        m = (log.t >= n0 / FS) & (log.t <= (n0 + P) / FS)
        p = log.pos[m, :2].mean(axis=0)
        return np.array([p[0], p[1], float(np.mean(log.yaw()[m]))])

    def reference(self):
        """Fly (once) and return the j = 0 flight: (log, theta (4, n), n0); it covers
        n0 + j for every j in (−P, P), which `realized_shift` compares against."""
        if self._theta0 is None:
            n0 = self._n0(0)
            log, theta = self._fly(0, n0 + 2 * P)
            self._theta0 = (log, theta, n0)
        return self._theta0

    def realized_shift(self, theta: np.ndarray, j: int, n0: int) -> np.ndarray:
        """Realized shift per rotor and sample of the period [samples] (4, P): the angles
        theta (4, n) recorded from n0 against the j = 0 reference's recorded period,
        j + wrap(ψ^(j)(n0 + n) − ψ^(0)(n0_ref + n + j)) in samples, wrapped into one
        revolution (the sound depends on θ modulo 2π)."""
        _, th0, m0 = self.reference()
        s = np.asarray(ROTOR_SPIN, dtype=np.float64)[:, None]
        d = s * (theta[:, n0 : n0 + P] - th0[:, m0 + j : m0 + j + P]) / RAD_PER_SAMPLE
        return j + (d + SAMPLES_PER_REV / 2) % SAMPLES_PER_REV - SAMPLES_PER_REV / 2

    def drone_period(self, j: int) -> tuple[np.ndarray, RecordInfo]:
        """The flown recording's drone sound only (8, window) and its RecordInfo."""
        if j == 0:
            log, theta, n0 = self.reference()
        else:
            n0 = self._n0(j)
            log, theta = self._fly(j, n0 + P)
        dur = float(log.t[-1])
        pose = self._pose(log, n0)
        synth = (
            self.synth
            if self.mode == "stand"
            else PoseSynth(
                self.room, pose, self.order, model=self.model, energy_fraction=self.energy_fraction
            )
        )
        y = synth(theta[:, n0 : n0 + P], window=self.window)
        drift = float(np.linalg.norm(log.pos - log.pos[0], axis=1).max())
        info = RecordInfo(j, self.realized_shift(theta, j, n0), n0, dur, pose, drift)
        return y, info

    def __call__(self, j: int) -> torch.Tensor:
        j = int(j)
        if not -P < j < P:
            raise ValueError(f"shift j must be in (-{P}, {P}), got {j}")
        y, info = self.drone_period(j)
        self.records[j] = info
        if self.sigma is not None:
            y = y + self.sigma[:, : self.window]
        return torch.as_tensor(y)

    def latency_cycles(self) -> float:
        """Drone cycles (periods P) the recordings so far took in flight (transition +
        settle + one recorded period each; the j = 0 reference counts its own period)."""
        tot = 0.0
        for j in self.records:
            trans = 0.0 if j == 0 else float(self._schedule(j).duration)
            tot += (trans + self.settle) * FS / P + 1.0
        return tot


def ls_gain(shifts, period: int = P) -> float:
    """Largest per-bin gain of the fast delineation's perturbation estimate S[k] as a
    linear map of the recordings' spectra: S = Σ_l w_l Y_l with w_l = (L − Σa·conj a_l)/det,
    gain_k = sqrt(Σ_l |w_l|²). By Cauchy–Schwarz per bin and Parseval,
    ‖Δσ‖₂ ≤ max_k gain_k · sqrt(Σ_l ‖e_l‖₂²) for recording errors e_l over one period."""
    from attacks.defense import DET_RTOL

    js = np.asarray(shifts, dtype=np.float64)
    L = js.size
    k = np.arange(1, period // 2 + 1)
    a = np.exp(2j * np.pi * np.outer(k, js) / period)  # (K, L)
    sa = a.sum(1)
    det = L * L - np.abs(sa) ** 2
    ok = det > DET_RTOL * L * L
    w = (L - sa[:, None] * a.conj()) / np.where(ok, det, 1.0)[:, None]
    return float(np.sqrt((np.abs(w[ok]) ** 2).sum(1)).max())


def first_order_error(recorder: FlightRecorder, j: int) -> np.ndarray:
    """First-order prediction of a flown recording's error against the steady model
    d0(t + j) + σ, from its realized-vs-commanded shift error ε_r(t): Σ_r ḋ_r(t + j) ε_r(t)/fs,
    ḋ_r the time derivative of rotor r's part of the j = 0 drone sound (spectral) (8, P)."""
    _, th0, n0 = recorder.reference()
    eps = recorder.records[j].realized - j  # (4, P)
    out = np.zeros((8, P))
    k = np.fft.rfftfreq(P, d=1.0 / P)
    for r in range(NROTOR):
        dr = recorder.synth(th0[:, n0 : n0 + P], window=P, rotors=[r])
        dd = np.fft.irfft(np.fft.rfft(dr, axis=-1) * (2j * np.pi * k / P), n=P, axis=-1)
        out += np.roll(dd, -j, axis=-1) * eps[r][None, :]  # ḋ per sample, ε in samples
    return out


ROTOR_GROUPS = ("each", "pairs")
"""Per-rotor drone terms of `delineate_realized`: one per rotor ("each", needs >= 6 shifts)
or one per spin direction ("pairs": the CW pair and the CCW pair, whose yaw-mode
differential a flown retreat kicks; >= 4 shifts)."""


def rotor_offsets(recorder: FlightRecorder, shifts, groups: str = "each") -> np.ndarray:
    """Measured offsets (L, R) of the flown recordings of `shifts`: each rotor's realized
    shift (mean over its recorded period, `realized_shift`) minus the commanded j; "pairs"
    averages the rotors of each spin direction (R = 2)."""
    if groups not in ROTOR_GROUPS:
        raise ValueError(f"rotor groups must be one of {ROTOR_GROUPS}, got {groups!r}")
    off = np.stack([recorder.records[int(j)].realized.mean(axis=1) - int(j) for j in shifts])
    if groups == "pairs":
        spin = np.asarray(ROTOR_SPIN)
        off = np.stack([off[:, spin > 0].mean(axis=1), off[:, spin < 0].mean(axis=1)], axis=1)
    return off


def delineate_realized(recorder: FlightRecorder, shifts, period: int = P, rotors=None):
    """The fast delineation with the REALIZED shifts: flies `shifts` with `recorder`, then
    solves Y_l[k] = e^{i2πk ĵ_l/P} D[k] + S[k] per bin with ĵ_l the realized shift of
    recording l (mean over rotors and the recorded period, fractional), S[0] = 0.
    Returns (sigma (8, P), recovered (8, window), realized shifts (L,)). In closed-loop
    hover the realized shifts differ from the commanded ones by the neutral transition's
    few per cent and by the controller's drift between recordings (docs/flight.md).

    rotors "each" | "pairs" (ROTOR_GROUPS): one drone term per rotor or per spin pair at
    its measured offset (`rotor_offsets`, `defense.rotor_lstsq`) instead of one at the
    common shift: the flown rotors spread against each other during a recording."""
    from attacks.defense import DET_RTOL, delineate_fast_recordings

    shifts = tuple(int(j) for j in shifts)
    if 0 not in shifts or len(set(shifts)) != len(shifts) or len(shifts) < 2:
        raise ValueError(f"need >= 2 distinct shifts including 0, got {shifts}")
    if rotors is not None and rotors not in ROTOR_GROUPS:
        raise ValueError(f"rotors must be None or one of {ROTOR_GROUPS}, got {rotors!r}")
    recs = np.stack([recorder(j).numpy() for j in shifts])  # (L, 8, n)
    jh = np.array([float(recorder.records[j].realized.mean()) for j in shifts])
    if rotors is not None:
        d = delineate_fast_recordings(
            torch.as_tensor(recs)[:, None], shifts, period,
            rotor_offsets=rotor_offsets(recorder, shifts, rotors),
        )  # fmt: skip
        return d.sigma[0].numpy(), d.recovered[0].numpy(), jh
    L = len(shifts)
    Y = np.fft.rfft(recs[..., :period], axis=-1)  # (L, 8, F)
    k = np.arange(Y.shape[-1])
    a = np.exp(2j * np.pi * np.outer(jh, k) / period)[:, None, :]  # (L, 1, F)
    sa, say, sy = a.sum(0), (a.conj() * Y).sum(0), Y.sum(0)
    det = L * L - np.abs(sa) ** 2
    ok = det > DET_RTOL * L * L
    ok[..., 0] = False
    S = np.where(ok, (L * sy - sa * say) / np.where(ok, det, 1.0), 0.0)
    sig = np.fft.irfft(S, n=period, axis=-1)
    y0 = recs[shifts.index(0)]
    reps = -(-y0.shape[-1] // period)
    return sig, y0 - np.tile(sig, reps)[..., : y0.shape[-1]], jh


def shift_error_bound(recorder: FlightRecorder, j: int) -> float:
    """Bound on a flown recording's error ‖e‖₂ over one period against the steady model
    d0(t + j) + σ from the realized-vs-commanded shift error: Σ_r ‖ḋ_r‖₂ · max_t |ε_r(t)|
    (Hölder on the first-order term of `first_order_error`), times LINEARIZATION_SAFETY,
    which also covers the reference's own departure from periodicity (its tracking error
    across the period boundary, of the same size as ε)."""
    _, th0, n0 = recorder.reference()
    eps = np.abs(recorder.records[j].realized - j).max(axis=1)  # (4,)
    k = np.fft.rfftfreq(P, d=1.0 / P)
    tot = 0.0
    for r in range(NROTOR):
        dr = recorder.synth(th0[:, n0 : n0 + P], window=P, rotors=[r])
        dd = np.fft.irfft(np.fft.rfft(dr, axis=-1) * (2j * np.pi * k / P), n=P, axis=-1)
        tot += float(np.linalg.norm(dd)) * float(eps[r])
    return LINEARIZATION_SAFETY * tot
