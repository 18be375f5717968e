"""Attackers who listen: latency-limited trackers against the delineation, with the shifts on
the flight core's timeline, 1 % microphone noise and a noise-calibrated detector.

The model. The drone flies a sequence of shifts j_1, j_2, ... (samples at fs); the common
shift of its sound ĵ(t) moves from one to the next along the flown transition (a
momentum-neutral retreat, `dronesim.feasibility.fast_shift`: the rotor angle goes back by
R = (j_prev − j) mod 512 samples, quintic in time, R·TRANSITION_S_PER_SAMPLE long) and is
held constant in between. Each shift is recorded for one period P, starting at the first
real-time sample that is a multiple of P (the steady speaker's phase) `settle` after its
transition ends. The drone's part of a recording is the steady clean window advanced by
j (`defense.steady_state_record`, exact in steady state); what the flown angles add to it
(the per-rotor spread, the clock) is measured in docs/closed-loop.md, not modelled here.

A tracker hears the drone and plays the attack σ at the drone's shift as it knew it τ
seconds ago: σ(t + s(t)), with, per `mode`,
- "prev": s(t) = ĵ(t − τ) (follows continuously, τ late: plays the previous shift until
  it has caught up);
- "keep": s(t) = the last shift the drone had held for τ (keeps playing the old shift
  through a transition and until τ after it, then jumps);
- "mute": σ(t + ĵ(t)) when ĵ(t − τ) = ĵ(t), silent otherwise (an oracle of when the drone
  moves, silent until locked: generous to the attacker).
τ = 0 is the synchronized attacker (knows the shift at once); a "steady" speaker never
tracks (s = 0). σ is one revolution periodic (the basis of harmonics of the rotor rate),
so its value at fractional times is interpolated from a 32× oversampled revolution
(relative error ≤ 1.3e-4 at 2 kHz).

Detector (`misfit_ratio`): the fast delineation's least-squares misfit per bin, averaged
over the speaker's band (up to 2 kHz) and divided by its average over a band above it
(NOISE_BAND), which carries the noise only. Without an attacker who leaves the model
"drone shifted + steady", both are noise (L − 2 degrees of freedom per bin) and the ratio
is ~1 whatever the noise level: a statistic calibrated from the noise estimate in the same
recordings. Its threshold is set on clean flights (same noise,
other seeds) at a false-positive rate; ROC curves from the two samples (`roc`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dronesim.constants import FS, SAMPLES_PER_REV, P

TRANSITION_S_PER_SAMPLE = 0.705 / 17
"""Duration of the fastest feasible momentum-neutral retreat per sample [s]: measured with
`dronesim.feasibility.fast_shift(room_small's modulation, -17)` = 0.705 s (the duration
formula is linear in the retreat once the dither is at its ripple limit: -240 gives
9.906 s against 0.705·240/17 = 9.95 s; docs/closed-loop.md, "Fast flown shifts")."""

TRACKER_MODES = ("prev", "keep", "mute")
"""Tracker behaviours (module docstring)."""

OVERSAMPLE = 32
"""Oversampling of one revolution of σ for interpolation at fractional times."""


def retreat(j_from: int, j_to: int) -> int:
    """Samples the rotor angle goes back from shift j_from to j_to: (j_from − j_to) mod 512
    (a momentum-neutral transition is a retreat; the sound at the speaker's harmonics
    depends on the shift modulo one revolution)."""
    return int((int(j_from) - int(j_to)) % SAMPLES_PER_REV)


@dataclass(frozen=True)
class Timeline:
    """The shifts as the flight core flies them, on real time (samples at fs)."""

    shifts: tuple
    """shifts: the shifts j_l in flight order (the first is held from t = 0) (L,)."""
    trans: tuple
    """trans: (start, end) of the transition into each shift [samples] (L,); (0, 0) first."""
    rec: tuple
    """rec: first recorded sample of each shift, a multiple of P (L,)."""
    profile: str = "quintic"
    """profile: the shift's path along each transition (`dronesim.schedule.SHIFT_PROFILES`:
    "quintic" or "late", most of the motion at the end)."""

    def _step(self, n: np.ndarray, a: float, b: float) -> np.ndarray:
        from dronesim.schedule import _late_step, _smoothstep

        f = _late_step if self.profile == "late" else _smoothstep
        return f(n.reshape(-1), float(a), max(float(b - a), 1e-9))[0].reshape(n.shape)

    def shift_at(self, n: np.ndarray) -> np.ndarray:
        """The drone's common shift ĵ at real-time samples n (any shape) [samples]; along a
        transition it retreats along `profile`, so it is continuous (not reduced mod 512)."""
        n = np.asarray(n, dtype=np.float64)
        out = np.full(n.shape, float(self.shifts[0]))
        cur = float(self.shifts[0])
        for j, (a, b) in zip(self.shifts[1:], self.trans[1:]):
            R = retreat(int(round(cur)) % SAMPLES_PER_REV, j)
            r = self._step(n, a, b) if b > a else (n >= a).astype(np.float64)
            out = np.where(n >= a, cur - R * r, out)
            cur = cur - R
        return out

    def held_at(self, n: np.ndarray, tau: float) -> np.ndarray:
        """The last shift held for τ samples before n ("keep" tracker)."""
        n = np.asarray(n, dtype=np.float64)
        out = np.full(n.shape, float(self.shifts[0]))
        cur = float(self.shifts[0])
        for j, (_, b) in zip(self.shifts[1:], self.trans[1:]):
            cur = cur - retreat(int(round(cur)) % SAMPLES_PER_REV, j)
            out = np.where(n >= b + tau, cur, out)
        return out

    @property
    def latency_samples(self) -> int:
        """Samples from the first transition's start to the last recording's end."""
        return int(self.rec[-1] + P)


def linear_transition_seconds(R: int) -> float:
    """Duration of a retreat by R samples from the linear law (TRANSITION_S_PER_SAMPLE)."""
    return float(R) * TRANSITION_S_PER_SAMPLE


class FastShiftDurations:
    """R -> duration [s] of `dronesim.feasibility.fast_shift(base, -R)` (cached); beyond
    `linear_from` samples the linear law, which the measured durations follow (see
    TRANSITION_S_PER_SAMPLE), so that long retreats need no minute-long check."""

    def __init__(self, base, linear_from: int = 32, profile: str = "quintic"):
        self.base, self.linear_from, self.cache = base, int(linear_from), {}
        self.profile = profile

    def __call__(self, R: int) -> float:
        R = int(R)
        if R == 0:
            return 0.0
        if R > self.linear_from:
            return linear_transition_seconds(R)
        if R not in self.cache:
            from dronesim.feasibility import fast_shift

            sch = fast_shift(self.base, -R, t0=0.05, profile=self.profile)
            self.cache[R] = float(sch.duration)
        return self.cache[R]


def flown_timeline(
    shifts, settle: float = 0.1, durations=None, align_end: bool = False, profile="quintic"
):
    """Timeline of `shifts` flown one after the other; the first is held from t = 0 and
    recorded from sample P.

    durations: R -> seconds of a retreat by R samples (default the linear law; 0 for every
    R gives instantaneous hops, not flyable). align_end False (the flown recorder's way,
    `attacks.flight_record`): each transition starts when the previous recording ends and
    its recording starts at the first multiple of P `settle` [s] after it ends. True (the
    race): each transition is started so that it ends exactly at a multiple of P, where
    its recording starts (settle ignored): no time for a tracker after the drone is there.
    """
    durations = linear_transition_seconds if durations is None else durations
    shifts = tuple(int(j) for j in shifts)
    trans, rec = [(0, 0)], [P]
    for jp, j in zip(shifts[:-1], shifts[1:]):
        free = rec[-1] + P
        dur = int(round(durations(retreat(jp, j)) * FS))
        if align_end:
            b = int(np.ceil((free + dur) / P)) * P
            trans.append((b - dur, b))
            rec.append(b)
        else:
            trans.append((free, free + dur))
            rec.append(int(np.ceil((free + dur + settle * FS) / P)) * P)
    return Timeline(shifts, tuple(trans), tuple(rec), profile)


KEYED_STEPS = (8, 12, 16)
"""Retreats [samples] of the keyed sequence (`dronesim defend --method keyed`, `--steps`):
with the late profile a 20-ms follower is behind by a fraction of the retreat where each
transition ends, so the gated misfit grows with the step squared while a transition of
8-16 samples stays short (0.4-0.5 s against 0.22-0.32 s for 1-3); docs/attacks.md,
"Eighth session". The sixth and seventh sessions' sequences used (1, 2, 3)."""


def keyed_shifts(key: int, nshift: int = 16, steps=KEYED_STEPS) -> tuple:
    """A secret shift sequence: 0, then cumulative retreats by steps drawn (seeded by the
    secret `key`) from `steps` [samples], so each transition is short (fast_shift of a few
    samples) while the set spans nshift·mean(step) samples, which conditions the least
    squares at the speaker's lowest harmonics (`ls_condition`)."""
    if nshift < 3:
        raise ValueError(f"a keyed sequence needs >= 3 shifts, got {nshift}")
    rng = np.random.default_rng(int(key))
    st = rng.choice(np.asarray(steps, dtype=np.int64), size=nshift - 1)
    return tuple(int(x) for x in np.concatenate([[0], -np.cumsum(st)]))


def ls_condition(shifts, bins=None, period: int = P) -> dict:
    """How well `shifts` separate drone and speaker: per bin the noise gain of the LS
    estimate of S, g_k = sqrt(Σ_l |w_l|²) (`attacks.flight_record.ls_gain`'s per-bin
    figure) and the coherence c_k = |mean e^{i2πk j/P}|; over `bins` (default the speaker
    basis' bins): the worst gain and coherence and the bin they occur at."""
    js = np.asarray(shifts, dtype=np.float64)
    k = speaker_bins(period) if bins is None else np.asarray(bins)
    a = np.exp(2j * np.pi * np.outer(k, js) / period)
    L = js.size
    sa = a.sum(1)
    det = L * L - np.abs(sa) ** 2
    w = (L - sa[:, None] * a.conj()) / np.maximum(det, 1e-300)[:, None]
    g = np.sqrt((np.abs(w) ** 2).sum(1))
    c = np.abs(a.mean(1))
    i = int(np.argmax(g))
    return {
        "worst_gain": float(g[i]),
        "worst_bin": int(k[i]),
        "worst_coherence": float(c.max()),
        "gain_lowest_bin": float(g[np.argmin(k)]),
    }


def revolution_table(sigma: torch.Tensor, oversample: int = OVERSAMPLE) -> torch.Tensor:
    """One revolution of a revolution-periodic σ (..., n >= 512) oversampled by FFT
    interpolation (..., 512·oversample + 1) (the last sample wraps to the first)."""
    s = sigma[..., :SAMPLES_PER_REV].to(torch.float64)
    S = torch.fft.rfft(s, dim=-1)
    n = SAMPLES_PER_REV * oversample
    up = torch.fft.irfft(S, n=n, dim=-1) * oversample
    return torch.cat([up, up[..., :1]], dim=-1)


def sample_table(table: torch.Tensor, t: np.ndarray, oversample: int = OVERSAMPLE):
    """σ at fractional samples t (n,) from `revolution_table` by linear interpolation."""
    x = (np.asarray(t, dtype=np.float64) % SAMPLES_PER_REV) * oversample
    i0 = np.floor(x).astype(np.int64)
    w = torch.as_tensor(x - i0, dtype=table.dtype)
    i0t = torch.as_tensor(i0)
    return table[..., i0t] * (1 - w) + table[..., i0t + 1] * w


def tracker_signal(
    table: torch.Tensor, tl: Timeline, n: np.ndarray, tau_ms: float | None, mode: str = "prev"
) -> torch.Tensor:
    """What the speaker plays at real-time samples n (..., len(n)) [Pa at the mics].

    tau_ms None: a steady speaker (never tracks). Otherwise a tracker with latency τ in
    `mode` (module docstring); τ = 0 is the synchronized attacker."""
    n = np.asarray(n, dtype=np.float64)
    if tau_ms is None:
        return sample_table(table, n)
    if mode not in TRACKER_MODES:
        raise ValueError(f"tracker mode must be one of {TRACKER_MODES}, got {mode!r}")
    tau = float(tau_ms) * 1e-3 * FS
    if tau < 0:
        raise ValueError(f"tracker latency must be >= 0 ms, got {tau_ms}")
    now = tl.shift_at(n)
    if mode == "prev":
        return sample_table(table, n + tl.shift_at(n - tau))
    if mode == "keep":
        return sample_table(table, n + (now if tau == 0 else tl.held_at(n, tau)))
    locked = torch.as_tensor(np.abs(tl.shift_at(n - tau) - now) < 1e-9, dtype=table.dtype)
    return sample_table(table, n + now) * locked


def recordings(
    clean: torch.Tensor,
    table: torch.Tensor | None,
    tl: Timeline,
    tau_ms: float | None = None,
    mode: str = "prev",
    noise: float = 0.01,
    seed: int = 0,
) -> torch.Tensor:
    """The L recordings (L, N, M, P) of the timeline: drone clean(t + j_l) (steady model)
    + the speaker (`tracker_signal`; table None: no attacker) + white noise of std
    noise × the clean signal's std per pose (seeded)."""
    clean = clean.to(torch.float64)
    g = torch.Generator().manual_seed(int(seed))
    std = clean.std(dim=(-2, -1), keepdim=True)
    out = []
    for j, n0 in zip(tl.shifts, tl.rec):
        d = torch.roll(clean[..., :P], shifts=-int(j), dims=-1)
        if table is not None:
            d = d + tracker_signal(table, tl, np.arange(n0, n0 + P), tau_ms, mode)
        if noise:
            d = d + noise * std * torch.randn(d.shape, generator=g, dtype=d.dtype)
        out.append(d)
    return torch.stack(out)


def speaker_bins(period: int = P) -> np.ndarray:
    """rfft bins that the speaker basis can occupy: harmonics h of the rotor rate inside
    [50, 2000] Hz, k = 8h (`attacks.perturbation.basis_freqs`)."""
    from attacks.perturbation import basis_freqs

    return np.rint(np.asarray(basis_freqs()) * period / FS).astype(np.int64)


NOISE_BAND = (4500.0, 6000.0)
"""Band [Hz] whose LS misfit estimates the noise: above the speaker's basis (≤ 2 kHz) and
where the drone's sound is weak, so a tracker's misfit (band-limited, plus the leakage of
its switching, which falls off with distance from its harmonics) barely reaches it."""


def _ls_residual(recs: torch.Tensor, shifts, period: int = P, rotor_offsets=None):
    """The fast delineation's per-bin LS residual Y_l − a_l D̂ − Ŝ (L, N, M, F) of
    recordings (L, N, M, P) at `shifts` (samples; fractional shifts, e.g. the realized ones
    a drone measures, enter the per-bin phase factor as they are), and the bins where the
    2 × 2 problem is solvable (F,) bool. L >= 3 (with 2 shifts the fit is exact: no
    residual).

    rotor_offsets ((L, R) or (N, L, R), samples): one drone term per rotor at its measured
    offset (`defense.rotor_lstsq`; the flown rotors spread against each other); the residual
    is scaled per bin by sqrt((L − 2)/dof) so that its noise level is the two-term model's
    (the statistics below keep their null of ~1). L >= R + 2."""
    shifts = tuple(float(j) for j in shifts)
    L = len(shifts)
    if L < 3:
        raise ValueError(f"the misfit detector needs >= 3 shifts, got {L}")
    Y = torch.fft.rfft(recs[..., :period].to(torch.float64), dim=-1)  # (L, N, M, F)
    if rotor_offsets is not None:
        from attacks.defense import rotor_lstsq

        nrot = np.shape(rotor_offsets)[-1]
        if L < nrot + 2:
            raise ValueError(f"{nrot} rotor terms need >= {nrot + 2} recordings, got {L}")
        _, R, dof, ok = rotor_lstsq(Y, shifts, rotor_offsets, period)
        ok = ok & (dof > 0).all(0).cpu().numpy()
        scale = torch.sqrt((L - 2) / dof.clamp_min(1).to(torch.float64)) * (dof > 0)
        return R * scale[None, :, None, :].to(R.device), ok
    k = torch.arange(Y.shape[-1], dtype=torch.float64)
    th = 2 * np.pi * torch.outer(torch.tensor(shifts, dtype=torch.float64), k) / period
    a = torch.polar(torch.ones_like(th), th)[:, None, None, :]
    sa, say, sy = a.sum(0), (a.conj() * Y).sum(0), Y.sum(0)
    det = (L * L - (sa * sa.conj()).real).clamp_min(1e-12)
    S = (L * sy - sa * say) / det
    D = (L * say - sa.conj() * sy) / det
    return Y - a * D - S, (det[0, 0] > 1e-6 * L * L).numpy()


def misfit_ratio(
    recs: torch.Tensor, shifts, period: int = P, band=NOISE_BAND, rotor_offsets=None
) -> torch.Tensor:
    """The detector statistic per pose (N,): the LS misfit per bin averaged over the speaker's
    band (bins 1 .. 2 kHz) divided by its average over the noise band `band`. When the
    recordings are "drone shifted + steady + white noise" both are the noise's (L − 2
    degrees of freedom per bin), so the ratio is ~1 at any noise level: the threshold is
    calibrated from the noise estimate in the same recordings. recs (L, N, M, P); L >= 3."""
    return _spectral_ratio(*_ls_residual(recs, shifts, period, rotor_offsets), period, band)


def _spectral_ratio(R: torch.Tensor, ok: np.ndarray, period: int = P, band=NOISE_BAND):
    """`misfit_ratio` from the residual and solvable bins of `_ls_residual`."""
    r = (R.abs() ** 2).sum(dim=(0, 2))  # (N, F)
    kmax = int(speaker_bins(period).max())
    sig = np.flatnonzero(ok[: kmax + 1])
    sig = sig[sig >= 1]
    lo, hi = (int(round(f * period / FS)) for f in band)
    noise = np.flatnonzero(ok[lo : hi + 1]) + lo
    return r[:, sig].mean(-1) / r[:, noise].mean(-1).clamp_min(1e-300)


GATE_S = 0.03
"""Length [s] of the gate of `gated_ratio`: where a tracker 20 ms late is still behind the
drone at the start of each recording of a race timeline (the late profile's stop, ~10 ms,
plus τ)."""


def gated_ratio(
    recs: torch.Tensor, shifts, period: int = P, gate_s: float | None = None, rotor_offsets=None
):
    """The gated detector statistic per pose (N,): the LS residual limited to the speaker's
    band (bins 1 .. 2 kHz), back in time, its energy per sample over the first `gate_s` of
    each recording divided by that over the rest. The residual of "drone shifted + steady +
    white noise" is stationary noise (the per-bin projection does not depend on time), so
    the ratio is ~1 at any noise level; a tracker that lags the drone where a race timeline
    starts its recordings (transition end = recording start) puts its whole misfit into the
    gate, so the same misfit is ~P/gate times larger against the noise there than averaged
    over the period (`misfit_ratio`). recs (L, N, M, P); L >= 3; gate_s None: GATE_S."""
    G = _gate_samples(gate_s, period)
    return _gated_ratio(*_ls_residual(recs, shifts, period, rotor_offsets), period, G)


def _gate_samples(gate_s: float | None, period: int = P) -> int:
    """The gate [samples] of `gated_ratio` (gate_s None: GATE_S); ValueError if it does not
    leave both parts of the period non-empty."""
    gate_s = GATE_S if gate_s is None else gate_s
    G = int(round(gate_s * FS))
    if not 0 < G < period:
        raise ValueError(f"gate must be in (0, {period / FS:.3f}) s, got {gate_s}")
    return G


def _gated_ratio(R: torch.Tensor, ok: np.ndarray, period: int, G: int) -> torch.Tensor:
    """`gated_ratio` from the residual and solvable bins of `_ls_residual`, gate G samples."""
    keep = np.zeros(R.shape[-1], dtype=bool)
    keep[1 : int(speaker_bins(period).max()) + 1] = True
    R = R * torch.as_tensor(keep & ok, dtype=R.real.dtype)
    e = (torch.fft.irfft(R, n=period, dim=-1) ** 2).sum(dim=(0, 2))  # (N, P)
    return e[:, :G].mean(-1) / e[:, G:].mean(-1).clamp_min(1e-300)


DETECTORS = ("spectral", "gated", "both")
"""Detector statistics: "spectral" (`misfit_ratio`, the sixth session's), "gated"
(`gated_ratio`), "both" (their maximum: the gate for lags at the recordings' start, the
spectral ratio for misfits spread over the whole recording, e.g. τ > P)."""


def detector_stat(
    recs: torch.Tensor, shifts, detector: str = "spectral", rotor_offsets=None
) -> torch.Tensor:
    """The statistic `detector` (DETECTORS) per pose (N,); ~1 without an attacker.
    rotor_offsets: per-rotor drone terms (`_ls_residual`)."""
    if detector == "spectral":
        return misfit_ratio(recs, shifts, rotor_offsets=rotor_offsets)
    if detector == "gated":
        return gated_ratio(recs, shifts, rotor_offsets=rotor_offsets)
    if detector == "both":  # one LS residual for both statistics
        G = _gate_samples(None)
        R, ok = _ls_residual(recs, shifts, rotor_offsets=rotor_offsets)
        return torch.maximum(_spectral_ratio(R, ok), _gated_ratio(R, ok, P, G))
    raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")


def roc(clean_stat, attacked_stat) -> tuple[np.ndarray, np.ndarray]:
    """ROC (fpr, tpr) over every threshold between the two samples of the statistic."""
    c = np.sort(np.asarray(clean_stat, dtype=np.float64))
    a = np.asarray(attacked_stat, dtype=np.float64)
    th = np.unique(np.concatenate([c, a, [np.inf, -np.inf]]))[::-1]
    fpr = np.array([(c > t).mean() for t in th])
    tpr = np.array([(a > t).mean() for t in th])
    return fpr, tpr


def threshold_at(clean_stat, fpr: float = 0.01) -> float:
    """The smallest threshold whose false-positive rate on `clean_stat` is <= fpr."""
    c = np.sort(np.asarray(clean_stat, dtype=np.float64))
    k = int(np.floor(fpr * c.size))
    return float(c[c.size - 1 - k]) if k < c.size else float(c[0])


def pooled_stats(stats_by_race, n: int, draws: int = 20000, seed: int = 0) -> np.ndarray:
    """The detector statistic pooled over `n` races flown with distinct keys: the geometric
    mean of their statistics (log-statistics add: a per-race shift of the mean adds up n
    times, the noise only √n times). `stats_by_race[k]` holds race k's statistics over noise
    seeds; each of `draws` pools takes n distinct races and one random seed of each."""
    races = [np.asarray(v, dtype=np.float64).ravel() for v in stats_by_race]
    if not 1 <= n <= len(races):
        raise ValueError(f"a pool of {n} races needs 1..{len(races)} races with statistics")
    if any(v.size == 0 or not np.all(v > 0) for v in races):
        raise ValueError("every race needs positive statistics (the detector's are > 0)")
    rng = np.random.default_rng(seed)
    out = np.empty(draws)
    for k in range(draws):
        pick = rng.choice(len(races), size=n, replace=False)
        out[k] = np.mean([np.log(races[j][rng.integers(races[j].size)]) for j in pick])
    return np.exp(out)


@dataclass
class Harness:
    """The localizer and synthesis of a checkpoint's test split under one attack.

    inputs: `attacks.problem.AttackInputs`; a, b: the attack's basis amplitudes (K,)."""

    inputs: object
    a: torch.Tensor
    b: torch.Tensor | None = None
    noise: float = 0.01
    batch_size: int = 32
    speaker: np.ndarray | None = None
    """speaker: position [m] (3,) (None: inputs.speaker)."""
    detector: str = "spectral"
    """detector: the statistic of `run` and of the PGD attacker's penalty (DETECTORS)."""

    def __post_init__(self):
        from attacks.perturbation import mic_perturbation
        from attacks.pgd import transfer_on_grid

        if self.detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {self.detector!r}")
        inp = self.inputs
        N = inp.clean.shape[0]
        spk = inp.speaker if self.speaker is None else self.speaker
        H = transfer_on_grid(inp.transfer, N, torch.tensor(spk, dtype=torch.float64))
        self.H = H.to(torch.complex128)
        with torch.no_grad():
            a = self.a.to(torch.float64)
            b = None if self.b is None else self.b.to(torch.float64)
            sig = mic_perturbation(a, b, self.H, SAMPLES_PER_REV)
        self.table = revolution_table(sig)
        self.clean = inp.clean.to(torch.float64)

    def locate_rms(self, windows: torch.Tensor, grad: bool = False):
        """Scaled RMS of the localizer on windows (N, M, n) against the truth (a float; with
        grad=True a differentiable 0-d tensor)."""
        inp = self.inputs
        out = []
        with torch.set_grad_enabled(grad):
            for lo in range(0, windows.shape[0], self.batch_size):
                sl = slice(lo, lo + self.batch_size)
                x = windows[sl].to(inp.clean.dtype)
                out.append(inp.model(x, inp.yaw[sl]))
            pred = torch.cat(out)
            e = torch.sqrt(((pred - inp.truth.to(pred.dtype)) ** 2).mean())
        return e if grad else float(e)

    def table_of(self, a: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
        """`revolution_table` of the attack with amplitudes a, b (K,) (differentiable)."""
        from attacks.perturbation import mic_perturbation

        sig = mic_perturbation(
            a.to(torch.float64), None if b is None else b.to(torch.float64), self.H,
            SAMPLES_PER_REV,
        )  # fmt: skip
        return revolution_table(sig)

    def with_amplitudes(self, a: torch.Tensor, b: torch.Tensor | None = None) -> Harness:
        """The same harness playing the attack a, b (K,)."""
        h = object.__new__(Harness)
        h.__dict__.update(self.__dict__)
        h.a, h.b = a.detach(), None if b is None else b.detach()
        with torch.no_grad():
            h.table = self.table_of(h.a, h.b)
        return h

    def tile(self, x: torch.Tensor) -> torch.Tensor:
        n = self.clean.shape[-1]
        return x.repeat(*([1] * (x.ndim - 1)), -(-n // P))[..., :n]

    def run(self, tl: Timeline, tau_ms=None, mode="prev", seed=0, attacker=True) -> dict:
        """Record the timeline under the attacker, delineate (fast LS with the commanded
        shifts, recovered = the j = 0 recording minus σ̂, tiled to the window) and localize.
        Returns recovered_rms, the detector statistic per pose, the undefended error of the
        same attacker in the j = 0 slot."""
        from attacks.defense import delineate_fast_recordings

        recs = recordings(
            self.clean, self.table if attacker else None, tl, tau_ms, mode, self.noise, seed
        )
        d = delineate_fast_recordings(recs, tl.shifts)
        i0 = tl.shifts.index(0)
        return {
            "recovered_rms": self.locate_rms(self.tile(d.recovered)),
            "undefended_rms": self.locate_rms(self.tile(recs[i0])),
            "stat": detector_stat(recs, tl.shifts, self.detector).numpy(),
        }

    def with_detector(self, detector: str) -> Harness:
        """The same harness judged by the statistic `detector` (DETECTORS)."""
        if detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")
        h = object.__new__(Harness)
        h.__dict__.update(self.__dict__)
        h.detector = detector
        return h

    def scaled(self, alpha: float) -> Harness:
        """The same harness with the attack scaled by alpha (a quieter speaker)."""
        h = object.__new__(Harness)
        h.__dict__.update(self.__dict__)
        h.table = self.table * float(alpha)
        return h


def parse_adversary(spec: str) -> tuple:
    """'steady' | 'synchronized' | 'tracker:TAU_MS[:MODE]' -> (tau_ms or None, mode);
    ValueError naming what is wrong."""
    if spec == "steady":
        return None, "prev"
    if spec == "synchronized":
        return 0.0, "prev"
    parts = spec.split(":")
    if parts[0] != "tracker" or len(parts) not in (2, 3):
        raise ValueError(
            f"--adversary {spec!r}: expected steady, synchronized or tracker:TAU_MS[:MODE]"
        )
    try:
        tau = float(parts[1])
    except ValueError:
        raise ValueError(f"--adversary {spec!r}: TAU_MS must be a number") from None
    if not (np.isfinite(tau) and 0 <= tau <= 10_000):
        raise ValueError(f"--adversary {spec!r}: TAU_MS must be in [0, 10000] ms")
    mode = parts[2] if len(parts) == 3 else "prev"
    if mode not in TRACKER_MODES:
        raise ValueError(f"--adversary {spec!r}: MODE must be one of {', '.join(TRACKER_MODES)}")
    return tau, mode


def pooled_race_stat(stats) -> np.ndarray:
    """Per pose, the geometric mean of the races' detector statistics (races × poses): the
    statistic of a defender that flies several races with distinct keys and decides once."""
    s = np.asarray(stats, dtype=np.float64)
    if s.ndim != 2 or not np.all(s > 0):
        raise ValueError("pooled_race_stat takes positive statistics, races × poses")
    return np.exp(np.log(s).mean(axis=0))


def _races(tl) -> list:
    """A timeline or a list of timelines (one per race, each with its own key)."""
    tls = list(tl) if isinstance(tl, list) else [tl]
    if not tls or not all(isinstance(t, Timeline) for t in tls):
        raise ValueError("expected a Timeline or a non-empty list of them (one per race)")
    return tls


def calibrate(
    h: Harness, tl, nseed: int = 5, fpr: float = 0.01, seed0: int = 100, per_pose: bool = False
):
    """The detector's clean-flight statistics (no attacker, the same noise, nseed seeds ×
    N poses) and the threshold at `fpr`; also the defended clean error (noise only, the
    first race's).

    `tl` a list of timelines: the defender flies them all (races with distinct keys) and
    pools each pose's statistic over them (`pooled_race_stat`); race i of seed s uses noise
    seed seed0 + s·races + i. `per_pose`: each pose's statistic in units of that pose's own
    clean median over nseed further draws (seeds from seed0 + 100 000: the defender knows its
    key and, roughly, its pose, so it can simulate its own clean flight), the threshold set
    on those ratios. Units fitted to the same draws as the threshold bias it low: 2.2 %
    false positives at a nominal 1 % measured on flown races (docs/attacks.md)."""
    tls = _races(tl)

    def draws(first):
        stats, rms = [], []
        for s in range(nseed):
            seeds = [first + s * len(tls) + i for i in range(len(tls))]
            runs = [h.run(t, seed=x, attacker=False) for t, x in zip(tls, seeds)]
            stats.append(pooled_race_stat([r["stat"] for r in runs]))
            rms.append(runs[0]["recovered_rms"])
        return np.stack(stats), rms  # (nseed, poses)

    C, rms = draws(seed0)
    unit = np.median(draws(seed0 + 100_000)[0], axis=0) if per_pose else np.ones(C.shape[1])
    c = (C / unit).ravel()
    return {"clean_stats": c, "threshold": threshold_at(c, fpr), "fpr": fpr,
            "defended_clean_rms": float(np.mean(rms)), "unit": unit, "races": len(tls),
            "per_pose": bool(per_pose)}  # fmt: skip


def attack_races(h: Harness, tl, cal: dict, tau_ms, mode: str, seed: int = 7):
    """One attacker against the defender's timeline or races (a list, as `calibrate`'s):
    (the first race's `Harness.run`, each pose's statistic pooled over the races in `cal`'s
    units); race i uses noise seed seed + i."""
    tls = _races(tl)
    runs = [h.run(t, tau_ms, mode, seed=seed + i) for i, t in enumerate(tls)]
    return runs[0], pooled_race_stat([r["stat"] for r in runs]) / cal.get("unit", 1.0)


def attack_cell(h: Harness, tl, cal: dict, tau_ms, mode: str, seed: int = 7) -> dict:
    """One attacker against the defender's timeline or races (`attack_races`): recovered
    error (the first race's), detection rate at the calibrated threshold, and the
    statistic's median."""
    r, stat = attack_races(h, tl, cal, tau_ms, mode, seed)
    det = float((stat > cal["threshold"]).mean())
    return {"tau_ms": tau_ms, "mode": mode if tau_ms is not None else "steady",
            "recovered_rms": r["recovered_rms"], "undefended_rms": r["undefended_rms"],
            "detection_rate": det, "stat_median": float(np.median(stat))}  # fmt: skip


def quietest_undetected(h, tl, cal, tau_ms, mode, seed: int = 7, steps: int = 6, rate=0.01):
    """The detector as the attacker's penalty, in one dimension: the loudest scale α in
    [0, 1] of the attack (bisection, `steps` halvings) whose detection rate is <= `rate`,
    and the recovered error it then reaches (the misfit grows as α², the attack's effect
    with α)."""
    lo, hi = 0.0, 1.0
    if attack_cell(h, tl, cal, tau_ms, mode, seed)["detection_rate"] <= rate:
        lo = 1.0
    else:
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if attack_cell(h.scaled(mid), tl, cal, tau_ms, mode, seed)["detection_rate"] <= rate:
                lo = mid
            else:
                hi = mid
    cell = attack_cell(h.scaled(lo), tl, cal, tau_ms, mode, seed) if lo > 0 else None
    return {"alpha": lo, "recovered_rms": None if cell is None else cell["recovered_rms"],
            "detection_rate": None if cell is None else cell["detection_rate"]}  # fmt: skip


PGD_KNOWLEDGE = ("key", "set", "none")
"""What the optimized attacker knows of a keyed defense: "key" (the secret sequence itself:
it optimizes on the defender's timeline), "set" (the scheme, nshift and the step set, not the
key: EOT over random keys), "none" (the scheme only: EOT over keys, step sets drawn from
subsets of 1..4 samples, or of 1..2·max(steps) when the defender's steps exceed 3, and
nshift in 8..24). Against the fixed-shift baselines "key" and
"set" coincide (there is no key)."""


@dataclass(frozen=True)
class PGDAdversary:
    """`--adversary adaptive-pgd:WEIGHT[:TAU_MS[:KNOWLEDGE]]`: a tracker (mode `mode`, latency
    tau_ms) whose attack signal is optimized by PGD through the fast delineation, the
    localizer and the detector: maximize the recovered scaled RMS − weight · mean over poses
    of log(max(stat / threshold, 1)) (the detector statistic above its threshold), the
    attack inside the (β, γ) budget (projected), expectation over the timelines that
    `knowledge` allows (PGD_KNOWLEDGE)."""

    weight: float
    tau_ms: float = 20.0
    knowledge: str = "set"
    mode: str = "prev"


def parse_pgd_adversary(spec: str) -> PGDAdversary:
    """'adaptive-pgd:WEIGHT[:TAU_MS[:KNOWLEDGE]]' -> PGDAdversary; ValueError naming what
    is wrong."""
    parts = spec.split(":")
    if parts[0] != "adaptive-pgd" or not 2 <= len(parts) <= 4:
        raise ValueError(f"--adversary {spec!r}: expected adaptive-pgd:WEIGHT[:TAU_MS[:KNOWLEDGE]]")
    try:
        w = float(parts[1])
        tau = float(parts[2]) if len(parts) > 2 else 20.0
    except ValueError:
        raise ValueError(f"--adversary {spec!r}: WEIGHT and TAU_MS must be numbers") from None
    if not (np.isfinite(w) and w >= 0):
        raise ValueError(f"--adversary {spec!r}: WEIGHT must be >= 0")
    if not (np.isfinite(tau) and 0 <= tau <= 10_000):
        raise ValueError(f"--adversary {spec!r}: TAU_MS must be in [0, 10000] ms")
    kn = parts[3] if len(parts) > 3 else "set"
    if kn not in PGD_KNOWLEDGE:
        choices = ", ".join(PGD_KNOWLEDGE)
        raise ValueError(f"--adversary {spec!r}: KNOWLEDGE must be one of {choices}")
    return PGDAdversary(w, tau, kn)


class KeyedTimelines:
    """Random keyed timelines for EOT (`PGD_KNOWLEDGE`), with cached fast_shift durations."""

    def __init__(self, base, nshift: int = 16, steps=KEYED_STEPS, profile: str = "late"):
        self.durations = FastShiftDurations(base, profile=profile)
        self.nshift, self.steps, self.profile = int(nshift), tuple(steps), profile

    def __call__(self, rng: np.random.Generator, knowledge: str) -> Timeline:
        nshift, steps = self.nshift, self.steps
        if knowledge == "none":
            nshift = int(rng.integers(8, 25))
            hi = 4 if max(self.steps) <= 3 else 2 * max(self.steps)  # 1..4 for (1, 2, 3)
            pool = np.arange(1, hi + 1)
            steps = tuple(int(x) for x in rng.choice(pool, int(rng.integers(1, 5)), False))
        key = int(rng.integers(0, 2**31))
        return flown_timeline(
            keyed_shifts(key, nshift, steps), durations=self.durations, align_end=True,
            profile=self.profile,
        )  # fmt: skip


def project_budget(a: torch.Tensor, scale, beta: float, gamma: float) -> torch.Tensor:
    """a (K,) scaled down (if needed) so that its peak <= β·A and power <= γ·G (the sine
    basis' budget, `attacks.perturbation.budget_scale` units)."""
    from attacks.perturbation import peak_and_power

    with torch.no_grad():
        peak, power = peak_and_power(a[None], None)
        f = min(1.0, float(beta * scale.amplitude / peak.max()),
                float(gamma * scale.power / power.max()) ** 0.5)  # fmt: skip
    return a * f


def adaptive_pgd(
    h: Harness,
    tl,
    cal: dict,
    adv: PGDAdversary,
    sampler=None,
    iterations: int = 30,
    beta: float = 1.0,
    gamma: float = 2.0,
    lr: float = 0.1,
    seed: int = 0,
    log=None,
) -> dict:
    """PGD on the attack amplitudes through the defense and its detector (`PGDAdversary`).

    h: the harness (its attack the start); tl: the defender's timeline, or its races (a list:
    each step then judges the first race alone, in `cal`'s units, and the result pools all
    of them); cal: `calibrate`'s (the threshold); sampler: `KeyedTimelines` for EOT
    (None: tl every step, as with a fixed-shift baseline or knowledge "key"). Adam steps of
    lr × the start's mean |a|, each followed by the budget projection; one timeline and one
    noise seed per step. Returns the optimized amplitudes' `attack_cell` on tl (fresh
    noise) plus the weight, knowledge and the objective's trace."""
    from attacks.defense import delineate_fast_recordings
    from attacks.perturbation import budget_scale

    scale = budget_scale(h.inputs.clean)
    a0 = project_budget(h.a.to(torch.float64), scale, beta, gamma)
    a = a0.clone().requires_grad_(True)
    opt = torch.optim.Adam([a], lr=lr * float(a0.abs().mean()))
    rng = np.random.default_rng(seed)
    thr = float(cal["threshold"])
    unit = torch.as_tensor(np.asarray(cal.get("unit", 1.0)), dtype=torch.float64)
    races = _races(tl)
    tl = races[0]  # the attacker's step judges one race (it does not know the others' keys)
    trace = []
    for it in range(iterations):
        t = tl if (sampler is None or adv.knowledge == "key") else sampler(rng, adv.knowledge)
        table = h.table_of(a)
        recs = recordings(h.clean, table, t, adv.tau_ms, adv.mode, h.noise, seed=1000 + it)
        d = delineate_fast_recordings(recs, t.shifts)
        err = h.locate_rms(h.tile(d.recovered), grad=True)
        stat = detector_stat(recs, t.shifts, h.detector) / unit
        pen = torch.log(torch.clamp(stat / thr, min=1.0)).mean()
        loss = -err + adv.weight * pen
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            a.copy_(project_budget(a, scale, beta, gamma))
        e, p_ = float(err.detach()), float(pen.detach())
        trace.append({"err": e, "penalty": p_,
                      "detected": float((stat.detach() > thr).double().mean())})  # fmt: skip
        if log is not None:
            log(f"  pgd {it}: err {e:.4f} penalty {p_:.4f}")
    cell = attack_cell(h.with_amplitudes(a.detach()), races, cal, adv.tau_ms, adv.mode)
    cell.update({"mode": f"pgd:{adv.weight:g}:{adv.knowledge}", "weight": adv.weight,
                 "knowledge": adv.knowledge, "trace": trace,
                 "amplitudes": a.detach().clone()})  # fmt: skip
    return cell
