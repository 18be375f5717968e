"""Phase-modulation perturbation delineation (paper §3.4, Alg. 1), a fast exact variant, the
δ-uncertainty analysis (appendix), and the recordings of attackers that know the defense.

Model. In steady state a recording at shift j is y_j(t) = d(t + j) + σ(t), t = 0..P−1:
the drone's sound d is advanced by j samples (the flight contract: a constant shift of j
samples maps θ(t) -> θ(t + j/fs)) while the speaker's σ does not move. Every function
takes `record(j) -> (..., M, n)` windows with n >= P, so the lead can plug in the flight
core (shift executed as a feasible transition) and the synthesis from simulated shaft
angles; `steady_state_record` is the ideal periodic recorder used in tests and in the
end-to-end attacks.

- Paper (Alg. 1): for every j in [0, P): at t_j = (−j) mod P the drone part of y_j equals
  d(0), so y_j(t_j) − y_0(0) = σ(t_j) − σ(0). P recordings recover σ − σ(0); the paper sets
  σ(0) = 0, leaving the constant offset δ = σ(0) per microphone in the "clean" estimate.
- Fast (ours): in the P-point DFT, Y_j[k] = e^{i2πkj/P} D[k] + S[k]. With a few shifts
  (chosen so that the phasors e^{i2πkj/P} are spread for every bin) the 2 × 2 least squares
  per bin gives D and S exactly; at k = 0 the drone and the speaker cannot be told apart by
  shifting, but the perturbation has no DC (every basis term is a full-period sine), so
  S[0] = 0 fixes the offset the paper leaves free.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dronesim.constants import P

Record = Callable[[int], torch.Tensor]
"""j -> microphone windows (..., M, n) recorded with every rotor shifted by j samples."""

DET_RTOL = 1e-6
"""A bin whose least-squares determinant L² − |Σ e^{iθ}|² is below DET_RTOL·L² cannot
separate drone and speaker with the chosen shifts; it is attributed to the drone."""


@dataclass(frozen=True)
class Delineation:
    """What a delineation recovered."""

    sigma: torch.Tensor
    """sigma: recovered perturbation over one period (..., M, P) [Pa]."""
    recovered: torch.Tensor
    """recovered: record(0) minus the recovered perturbation (..., M, n): the localizer input."""
    shifts: tuple[int, ...]
    """shifts: the shifts j [samples] executed, in order."""
    latency_cycles: float
    """latency_cycles: drone cycles (periods P) spent recording: one per shift."""
    ambiguous_bins: int = 0
    """ambiguous_bins: bins the shifts could not separate (fast method only)."""
    residual: torch.Tensor | None = None
    """residual: least-squares misfit energy / recording energy (...,) (fast, L >= 3): ~0
    for a steady speaker, > 0 when the sound is not drone-shifted + constant (a detector)."""


def _tile(x: torch.Tensor, n: int) -> torch.Tensor:
    reps = -(-n // x.shape[-1])
    return x.repeat(*([1] * (x.ndim - 1)), reps)[..., :n]


def steady_state_record(
    clean: torch.Tensor, sigma: torch.Tensor, synchronized: bool = False
) -> Record:
    """An ideal periodic recorder: record(j)(t) = clean(t + j) + σ(t).

    clean, sigma (..., M, n) with P-periodic content (steady state). With `synchronized`
    the attacker tracks the rotor phase and its sound moves with the shift:
    record(j)(t) = clean(t + j) + σ(t + j) (attacker (a)).
    """

    def record(j: int) -> torch.Tensor:
        d = torch.roll(clean, shifts=-int(j), dims=-1)  # d(t + j)
        s = torch.roll(sigma, shifts=-int(j), dims=-1) if synchronized else sigma
        return d + s

    return record


def delineate_paper(
    record: Record, period: int = P, zero_mean: bool = False, settle_cycles: float = 0.0
) -> Delineation:
    """The paper's Alg. 1: one shift per sample of the period.

    σ̂(t_j) = y_j(t_j) − y_0(0) with t_j = (−j) mod P, which is σ(t_j) − σ(0). With
    `zero_mean` (our fix, exact for a DC-free perturbation) the mean of σ̂ over the period
    is removed, which restores σ(0) = −mean(σ − σ(0)). settle_cycles: extra cycles per shift
    spent on the transition before recording (latency only).
    """
    y0 = record(0)
    if y0.shape[-1] < period:
        raise ValueError(f"record windows ({y0.shape[-1]} samples) shorter than P={period}")
    sig = torch.zeros(y0.shape[:-1] + (period,), dtype=y0.dtype, device=y0.device)
    for j in range(1, period):
        t = (-j) % period
        sig[..., t] = record(j)[..., t] - y0[..., 0]
    if zero_mean:
        sig = sig - sig.mean(dim=-1, keepdim=True)
    return Delineation(
        sigma=sig,
        recovered=y0 - _tile(sig, y0.shape[-1]),
        shifts=tuple(range(period)),
        latency_cycles=float(period * (1.0 + settle_cycles)),
    )


def shift_coherence(shifts, period: int = P) -> float:
    """max over bins k = 1..P/2 of |mean_l e^{i2πk j_l/P}|: 1 means some bin is not
    separable, lower is better conditioned (the LS determinant per bin is L²(1 − c_k²))."""
    k = np.arange(1, period // 2 + 1)
    ph = np.exp(2j * np.pi * np.outer(k, np.asarray(shifts)) / period)
    return float(np.abs(ph.mean(axis=1)).max())


def choose_shifts(nshift: int = 3, period: int = P, seed: int = 0, trials: int = 2000):
    """A few shifts (0 first) minimizing the worst-bin coherence (random search, seeded).

    Exact without noise for any L >= 2 whose phasors differ at every bin, but by Dirichlet's
    simultaneous approximation some bin k has all k·j_l within ~P^(-1/(L-1)) of a multiple
    of P, so the worst-bin coherence c stays near 1 for few shifts (P = 4096: L = 4 gives
    c ≈ 0.987, L = 6 c ≈ 0.91); the noise gain at that bin is 1/sqrt(L(1 − c²)).
    """
    if not 2 <= nshift <= period:
        raise ValueError(f"nshift must be in [2, {period}], got {nshift}")
    rng = np.random.default_rng(seed)
    best, best_c = None, np.inf
    for _ in range(trials):
        js = [0] + sorted(rng.choice(np.arange(1, period), nshift - 1, replace=False).tolist())
        c = shift_coherence(js, period)
        if c < best_c:
            best, best_c = js, c
    return tuple(int(j) for j in best)


def delineate_fast_recordings(
    recordings: torch.Tensor,
    shifts,
    period: int = P,
    settle_cycles: float = 0.0,
    rotor_offsets=None,
) -> Delineation:
    """Exact least-squares delineation from L recordings (L, ..., M, n) at `shifts`.

    Solves Y_l[k] = a_l D[k] + S[k], a_l = e^{i2πk j_l/P}, per bin (normal equations of
    the 2 × 2 problem in closed form); S[0] = 0. Differentiable (torch ops only).
    recovered = recordings[shifts.index(0)] − σ̂ tiled (requires shift 0 among `shifts`).
    rotor_offsets ((L, R) or (N, L, R) samples, recordings (L, N, M, n)): one drone term per
    rotor at its measured offset (`rotor_lstsq`), for flown recordings whose rotors spread
    against each other; needs L >= R + 2.
    """
    shifts = tuple(int(j) for j in shifts)
    if 0 not in shifts:
        raise ValueError("the fast delineation needs shift 0 among the shifts")
    if len(set(shifts)) != len(shifts) or len(shifts) < 2:
        raise ValueError(f"need >= 2 distinct shifts, got {shifts}")
    L = len(shifts)
    if recordings.shape[0] != L or recordings.shape[-1] < period:
        raise ValueError(f"recordings {tuple(recordings.shape)} do not fit {L} shifts, P={period}")
    Y = torch.fft.rfft(recordings[..., :period], dim=-1)  # (L, ..., M, F)
    if rotor_offsets is not None:
        return _delineate_rotors(recordings, Y, shifts, period, settle_cycles, rotor_offsets)
    k = torch.arange(Y.shape[-1], dtype=torch.float64)
    th = 2 * np.pi * torch.outer(torch.tensor(shifts, dtype=torch.float64), k) / period
    a = torch.polar(torch.ones_like(th), th).to(Y.dtype).to(Y.device)  # (L, F)
    a = a.reshape((L,) + (1,) * (Y.ndim - 2) + (Y.shape[-1],))
    sa = a.sum(0)  # Σ a_l
    say = (a.conj() * Y).sum(0)  # Σ conj(a_l) y_l
    sy = Y.sum(0)
    det = L * L - (sa * sa.conj()).real  # L² − |Σa|²  (per bin)
    ok = det > DET_RTOL * L * L
    ok[..., 0] = False  # DC: S[0] = 0 (perturbation has no DC)
    safe = torch.where(ok, det, torch.ones_like(det))
    S = torch.where(ok, (L * sy - sa * say) / safe, torch.zeros_like(sy))
    D = torch.where(ok, (L * say - sa.conj() * sy) / safe, sy / L)
    fit = a * D + S
    w = torch.ones(Y.shape[-1], dtype=torch.float64, device=Y.device)
    w[1:] = 2.0  # one-sided spectrum: count the mirrored bins
    if period % 2 == 0:
        w[-1] = 1.0
    mis = ((Y - fit).abs() ** 2 * w).sum(dim=(0, -1))
    tot = ((Y.abs() ** 2) * w).sum(dim=(0, -1)).clamp_min(1e-300)
    sig = torch.fft.irfft(S, n=period, dim=-1)
    y0 = recordings[shifts.index(0)]
    amb = int((~ok[..., 1:]).sum())
    return Delineation(
        sigma=sig,
        recovered=y0 - _tile(sig, y0.shape[-1]),
        shifts=shifts,
        latency_cycles=float(L * (1.0 + settle_cycles)),
        ambiguous_bins=amb,
        residual=mis.sum(dim=-1) / tot.sum(dim=-1),  # over mics: (...,)
    )


def _delineate_rotors(recordings, Y, shifts, period, settle_cycles, rotor_offsets):
    """`delineate_fast_recordings` with per-rotor drone terms (`rotor_lstsq`)."""
    L = len(shifts)
    nrot = np.shape(rotor_offsets)[-1]
    if recordings.ndim != 4:
        raise ValueError(
            f"per-rotor delineation takes recordings (L, N, M, n), got {tuple(recordings.shape)}"
        )
    if L < nrot + 2:
        raise ValueError(f"{nrot} rotor terms need >= {nrot + 2} shifts, got {L}")
    S, R, _, ok = rotor_lstsq(Y, shifts, rotor_offsets, period)
    w = torch.ones(Y.shape[-1], dtype=torch.float64, device=Y.device)
    w[1:] = 2.0
    if period % 2 == 0:
        w[-1] = 1.0
    mis = ((R.abs() ** 2) * w).sum(dim=(0, -1))
    tot = ((Y.abs() ** 2) * w).sum(dim=(0, -1)).clamp_min(1e-300)
    sig = torch.fft.irfft(S, n=period, dim=-1).to(recordings.dtype)
    y0 = recordings[shifts.index(0)]
    return Delineation(
        sigma=sig,
        recovered=y0 - _tile(sig, y0.shape[-1]),
        shifts=shifts,
        latency_cycles=float(L * (1.0 + settle_cycles)),
        ambiguous_bins=int((~ok[1:]).sum()),
        residual=mis.sum(dim=-1) / tot.sum(dim=-1),
    )


RANK_RTOL = 1e-4
"""Singular values below this fraction of a bin's largest count as zero in the per-rotor
least squares (`rotor_lstsq`). Rotors at nearly the same offset make nearly equal columns;
kept, their tiny singular directions amplify the recordings' small model errors into σ̂;
cut too high, the real per-rotor structure is lost. Measured (σ̂ error relative to σ,
`tests/attacks/test_closedloop_flight_record.py`'s speaker, six shifts, one term per
rotor): on the test stand (offsets < 0.01 sample) 1e-6 gives 0.20, 1e-5 to 1e-3 give
4.6e-5 (the common fit's); flown with fast transitions in hover (spread 10 samples) 1e-6
to 1e-4 give 0.010-0.011 and 1e-3 gives 0.117 (the common fit: 0.075). On the flown race
(docs/attacks.md, "Tenth session") 1e-6 to 1e-4 give the same misfit statistic."""


def rotor_lstsq(Y: torch.Tensor, shifts, rotor_offsets, period: int = P, drone_terms: bool = False):
    """Per-bin least squares with one drone term per rotor: Y_l[k] = Σ_i a_li D_i[k] + S[k],
    a_li = e^{i2πk(j_l + δ_li)/P}, δ_li the measured offset of rotor i in recording l
    (realized minus commanded shift [samples], e.g. its mean over the recording read from
    the shaft encoders). With every δ equal it is the common two-term problem.

    Y (L, N, M, F) complex spectra of the recordings; rotor_offsets (L, R) for all poses or
    (N, L, R) per pose. Returns (S (N, M, F), residual (L, N, M, F), dof (N', F) = L − rank,
    ok (F,) bins where S is separable from the drone terms in every pose (bin 0 never)).
    The rank is the number of singular values above RANK_RTOL × the largest; S is the
    minimum-norm solution's last coefficient. Differentiable in Y. drone_terms=True appends the
    drone terms D (N, R, M, F) of the same solution (rotor i at offset 0: the drone's sound
    on its schedule)."""
    L, N = Y.shape[0], Y.shape[1]
    F = Y.shape[-1]
    off = torch.as_tensor(np.asarray(rotor_offsets, dtype=np.float64))
    if off.ndim == 2:
        off = off[None]
    if off.ndim != 3 or off.shape[1] != L or off.shape[0] not in (1, N):
        raise ValueError(
            f"rotor_offsets must be (L, R) or (N, L, R) with L = {L} recordings and N = {N} "
            f"poses, got {tuple(off.shape)}"
        )
    if not torch.isfinite(off).all():
        raise ValueError("rotor_offsets contain NaN or inf")
    j = torch.tensor([float(v) for v in shifts], dtype=torch.float64)[None, :, None] + off
    k = torch.arange(F, dtype=torch.float64)
    th = 2 * np.pi * k[None, :, None, None] * j[:, None] / period  # (N', F, L, R)
    drone = torch.polar(torch.ones_like(th), th)
    A = torch.cat([drone, torch.ones_like(drone[..., :1])], dim=-1).to(Y.device)
    U, s, Vh = torch.linalg.svd(A, full_matrices=False)
    keep = s > RANK_RTOL * s[..., :1]
    sd = torch.linalg.svdvals(drone.to(Y.device))
    rank_d = (sd > RANK_RTOL * sd[..., :1]).sum(-1)
    rank = keep.sum(-1)
    ok = ((rank == rank_d + 1).all(0)).cpu().numpy()
    ok[0] = False
    Yf = Y.permute(1, 3, 0, 2).to(A.dtype)  # (N, F, L, M)
    Uk = U * keep[..., None, :].to(U.dtype)
    R = Yf - Uk @ (Uk.conj().transpose(-1, -2) @ Yf)
    inv_s = torch.where(keep, 1.0 / s.clamp_min(1e-300), torch.zeros_like(s)).to(U.dtype)
    coef = Vh.conj().transpose(-1, -2) @ (inv_s[..., None] * (U.conj().transpose(-1, -2) @ Yf))
    S = coef[..., -1, :] * torch.as_tensor(ok, device=Y.device)[:, None]  # (N, F, M)
    out = (S.permute(0, 2, 1), R.permute(2, 0, 3, 1), L - rank, ok)
    if drone_terms:
        out = out + (coef[..., :-1, :].permute(0, 2, 3, 1),)  # (N, R, M, F)
    return out


def delineate_fast(
    record: Record, shifts=None, nshift: int = 4, period: int = P, seed: int = 0, **kw
) -> Delineation:
    """Fast delineation driving `record` for a few shifts (see delineate_fast_recordings)."""
    shifts = choose_shifts(nshift, period, seed) if shifts is None else tuple(shifts)
    recs = torch.stack([record(j) for j in shifts])
    return delineate_fast_recordings(recs, shifts, period, **kw)


# ---- Defense maps for attackers that optimize through the defense -------------------------


def paper_defense_map(clean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """What Alg. 1 hands the localizer for a steady-state, non-synchronized perturbation:
    clean + σ(0) (a constant offset δ per microphone). Closed form of `delineate_paper`
    on `steady_state_record` (tested against the loop); sigma (nslot, b, M, n), slot 0."""
    return clean + sigma[0][..., :1]


def fast_defense_map(shifts, period: int = P, order_sampler=None) -> Callable:
    """The fast delineation as a differentiable map (clean, σ (nslot, b, M, n)) -> input.

    Recording slot l is made with shift shifts[order[l]] while the attacker plays σ of
    slot l mod nslot. order_sampler() -> permutation of range(L) randomizes the order
    (the defender's secret); None keeps the listed order.
    """
    shifts = tuple(int(j) for j in shifts)
    L = len(shifts)

    def defend(clean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        order = list(range(L)) if order_sampler is None else list(order_sampler())
        used = [shifts[o] for o in order]
        recs = torch.stack(
            [
                torch.roll(clean, shifts=-used[l], dims=-1) + sigma[l % sigma.shape[0]]
                for l in range(L)
            ]
        )
        return delineate_fast_recordings(recs, used, period).recovered

    return defend


def random_order_sampler(L: int, seed: int = 0) -> Callable[[], list[int]]:
    """A seeded sampler of random shift orders (expectation over transformations)."""
    rng = np.random.default_rng(seed)
    return lambda: rng.permutation(L).tolist()


# ---- δ uncertainty (appendix) --------------------------------------------------------------


def delta_uncertainty(
    model, clean: torch.Tensor, yaw: torch.Tensor, delta: torch.Tensor, batch_size: int = 32
) -> dict:
    """Sensitivity of the localizer to the paper's unrecovered offset δ = σ(0) per mic.

    clean (N, M, n), yaw (N,), delta (N, M) [Pa]. Per pose returns
    - grad_linf: max over outputs c of ‖∂F_c/∂s‖∞ (the paper's L∞ gradient norm);
    - paper_product: max_m |δ_m| · grad_linf (the appendix's figure);
    - first_order: ‖Σ_{m,t} δ_m ∂F/∂s_m(t)‖₂, the linearized change of the estimate for the
      constant offset (the paper's product is not a bound for an offset on all n samples;
      ‖δ‖∞·‖∇F‖₁ is, reported as bound_l1);
    - actual: ‖F(s + δ) − F(s)‖₂ (scaled units).
    """
    out = {k: [] for k in ("grad_linf", "paper_product", "first_order", "bound_l1", "actual")}
    N = clean.shape[0]
    for lo in range(0, N, batch_size):
        sl = slice(lo, min(lo + batch_size, N))
        x = clean[sl].detach().clone().requires_grad_(True)
        d = delta[sl].detach()
        pred = model(x, yaw[sl])
        grads = []
        for c in range(pred.shape[1]):
            (g,) = torch.autograd.grad(pred[:, c].sum(), x, retain_graph=c + 1 < pred.shape[1])
            grads.append(g)
        G = torch.stack(grads, 1)  # (b, 2, M, n)
        dabs = d.abs().amax(dim=1)
        linf = G.abs().amax(dim=(2, 3)).amax(dim=1)
        l1 = G.abs().sum(dim=(2, 3)).amax(dim=1)
        fo = torch.linalg.norm((G * d[:, None, :, None]).sum(dim=(2, 3)), dim=1)
        with torch.no_grad():
            act = torch.linalg.norm(model(x + d[..., None], yaw[sl]) - pred, dim=1)
        out["grad_linf"].append(linf)
        out["paper_product"].append(dabs * linf)
        out["first_order"].append(fo)
        out["bound_l1"].append(dabs * l1)
        out["actual"].append(act)
    return {k: torch.cat(v).detach().cpu().numpy() for k, v in out.items()}
