"""`dronesim defend`: the phase-modulation delineation against a stored attack.

    dronesim defend --attack DIR --method paper|fast --out DIR
        [--nshift 4] [--attacker steady|synchronized] [--verify 1]

Rebuilds the attack's test split (DIR/inputs.json), plays its perturbation from its speaker
position, delineates and localizes. Writes OUT/summary.json (recovered_rms, clean_rms,
attacked_rms, latency_cycles against the paper's P, the recovered-signal error relative to
the clean signal), OUT/heatmap.png (clean / attacked / recovered) and, for the paper
method, the δ-uncertainty analysis OUT/delta.npz and OUT/delta.png.

Recorder. The steady-state recorder `defense.steady_state_record` gives, for a constant
shift j, exactly the windows that the flight core + synthesis produce once the transition
and the room's reverberation have died out (d(t + j) + σ(t)). The paper method over P =
4096 shifts is evaluated on the whole split by its closed form clean + σ(0)
(`paper_defense_map`); `--verify K` runs the literal per-shift loop on K samples and
reports the largest deviation from the closed form.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from attacks.cli_attack import _write_json_atomic, heatmap, load_inputs
from attacks.defense import (
    choose_shifts,
    delineate_fast,
    delineate_paper,
    delta_uncertainty,
    paper_defense_map,
    steady_state_record,
)
from attacks.pgd import perturbations, rms_error, transfer_on_grid
from dronesim.constants import FS, P
from dronesim.errors import UserError, read_json


def add_arguments(p) -> None:
    p.add_argument("--attack", required=True, help="directory written by `dronesim attack`")
    p.add_argument("--method", choices=("paper", "fast"), default="paper")
    p.add_argument("--nshift", type=int, default=4, help="shifts of the fast method")
    p.add_argument(
        "--attacker",
        choices=("steady", "synchronized"),
        default="steady",
        help="synchronized: the speaker tracks the rotor phase (moves with the shifts)",
    )
    p.add_argument("--verify", type=int, default=1, help="samples for the literal loop check")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--knowing",
        action="store_true",
        help="also run the attackers that know the defense at the attack's (β, γ)",
    )
    p.add_argument("--iterations", type=int, default=100, help="PGD iterations (--knowing)")
    p.add_argument("--out", required=True)


def on_model_device(model: torch.nn.Module):
    """`model` as a function of CPU tensors: the inputs (windows (B, nmic, window), yaw (B,))
    go to the model's device, the predictions (B, 2) come back to the CPU. The defense
    works on the CPU windows of `load_inputs` while `--device cuda` put the localizer on
    the GPU (its input_norm statistics then live there). Differentiable."""
    tensors = [*model.parameters(), *model.buffers()]
    dev = tensors[0].device if tensors else torch.device("cpu")

    def call(x: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        return model(x.to(dev), yaw.to(dev)).cpu()

    return call


def defend(
    inputs,
    a: torch.Tensor,
    b: torch.Tensor | None,
    speaker: np.ndarray,
    method: str,
    out: Path,
    nshift: int = 4,
    attacker: str = "steady",
    verify: int = 1,
    batch_size: int = 32,
    seed: int = 0,
    period: int = P,
) -> dict:
    """Delineate the perturbation (a, b) [Pa at 1 m] from `speaker` for every sample of
    `inputs` (cli_attack.AttackInputs), localize, write OUT; returns the summary."""
    if method not in ("paper", "fast"):
        raise ValueError(f"method must be paper or fast, got {method!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    N, M, n = inputs.clean.shape
    model = on_model_device(inputs.model)
    a = a.reshape(-1, a.shape[-1])[:1]  # slot 0: a steady attacker plays one signal
    b = None if b is None else b.reshape(-1, b.shape[-1])[:1]
    H = transfer_on_grid(inputs.transfer, N, torch.tensor(speaker, dtype=torch.float64))
    sync = attacker == "synchronized"
    shifts = choose_shifts(nshift, period, seed) if method == "fast" else tuple(range(period))
    preds = {"clean": [], "attacked": [], "recovered": []}
    sig_err, sig_ref, delta = [], [], []
    latency, verify_dev = None, 0.0
    with torch.no_grad():
        for lo in range(0, N, batch_size):
            sl = slice(lo, min(lo + batch_size, N))
            c = inputs.clean[sl]
            sig = perturbations(a, b, H[sl], n)[0]
            if method == "fast":
                d = delineate_fast(steady_state_record(c, sig, sync), shifts=shifts, period=period)
                rec, latency = d.recovered, d.latency_cycles
            else:
                rec = (c + sig) if sync else paper_defense_map(c, sig[None])
                latency = float(period)
                delta.append(sig[..., 0] if not sync else torch.zeros_like(sig[..., 0]))
            preds["clean"].append(model(c, inputs.yaw[sl]))
            preds["attacked"].append(model(c + sig, inputs.yaw[sl]))
            preds["recovered"].append(model(rec, inputs.yaw[sl]))
            sig_err.append(((rec - c) ** 2).sum())
            sig_ref.append((c**2).sum())
        if method == "paper":
            for i in range(min(verify, N)):
                c = inputs.clean[i : i + 1]
                sig = perturbations(a, b, H[i : i + 1], n)[0]
                lit = delineate_paper(steady_state_record(c, sig, sync), period=period).recovered
                closed = (c + sig) if sync else paper_defense_map(c, sig[None])
                verify_dev = max(verify_dev, float((lit - closed).abs().max()))
    pr = {k: torch.cat(v) for k, v in preds.items()}
    err = {k: torch.linalg.norm(v - inputs.truth, dim=1).numpy() for k, v in pr.items()}
    summary = {
        "method": method,
        "attacker": attacker,
        "n_samples": N,
        "clean_rms": rms_error(pr["clean"], inputs.truth),
        "attacked_rms": rms_error(pr["attacked"], inputs.truth),
        "recovered_rms": rms_error(pr["recovered"], inputs.truth),
        "recovered_err_mean": float(err["recovered"].mean()),
        "recovered_err_std": float(err["recovered"].std()),
        "recovered_signal_rel_error": float(torch.sqrt(sum(sig_err) / sum(sig_ref))),
        "latency_cycles": latency,
        "latency_seconds": latency * period / FS,
        "paper_latency_cycles": float(period),
        "shifts": list(shifts) if method == "fast" else f"0..{period - 1}",
        "speaker": list(map(float, speaker)),
    }
    if method == "paper":
        summary["verify_literal_loop_max_dev"] = verify_dev
        dl = torch.cat(delta)
        du = delta_uncertainty(model, inputs.clean, inputs.yaw, dl, batch_size=batch_size)
        np.savez(out / "delta.npz", poses=inputs.poses, delta=dl.numpy(), **du)
        summary["delta_abs_max"] = float(dl.abs().max())
        summary["delta_paper_product_max"] = float(du["paper_product"].max())
        summary["delta_actual_shift_max"] = float(du["actual"].max())
        summary["delta_actual_shift_mean"] = float(du["actual"].mean())
        heatmap(
            out / "delta.png",
            inputs.poses,
            {"paper |δ|·‖∇F‖∞": du["paper_product"], "actual ‖ΔF‖": du["actual"]},
            title="δ = σ(0) uncertainty",
        )
    heatmap(
        out / "heatmap.png",
        inputs.poses,
        {"clean": err["clean"], "attacked": err["attacked"], "recovered": err["recovered"]},
        title=f"defense: {method}, attacker: {attacker}",
        markers={"speaker": (speaker[0], speaker[1], "tab:blue")},
    )
    _write_json_atomic(out / "summary.json", summary)
    return summary


def run(args) -> int:
    adir = Path(args.attack)
    for f in ("inputs.json", "amplitudes.json", "summary.json"):
        if not (adir / f).exists():
            raise FileNotFoundError(f"{adir / f} missing: not a `dronesim attack` directory")
    what = "a `dronesim attack` directory's"
    meta = read_json(
        adir / "inputs.json",
        f"{what} inputs",
        ("model", "room", "order", "spacing", "norient", "split", "max_samples", "speaker_height"),
    )
    amps = read_json(adir / "amplitudes.json", f"{what} amplitudes", ("a", "b"))
    summary = read_json(adir / "summary.json", f"{what} summary", ("speaker",))
    try:
        speaker = np.asarray(summary["speaker"], dtype=np.float64).reshape(3)
        a = torch.tensor(amps["a"], dtype=torch.float64)
        b = None if amps["b"] is None else torch.tensor(amps["b"], dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise UserError(f"{adir}: malformed speaker or amplitudes ({exc})") from None
    if not (np.isfinite(speaker).all() and torch.isfinite(a).all()):
        raise UserError(f"{adir}: the speaker position or amplitudes are not finite")
    if b is not None and not torch.isfinite(b).all():
        raise UserError(f"{adir}: the amplitudes are not finite")
    ns = argparse.Namespace(**meta, device=args.device)
    inputs = load_inputs(ns)
    dt = inputs.clean.dtype
    a = a.to(dt)
    b = None if b is None else b.to(dt)
    s = defend(
        inputs,
        a,
        b,
        speaker,
        args.method,
        Path(args.out),
        nshift=args.nshift,
        attacker=args.attacker,
        verify=args.verify,
        batch_size=args.batch_size,
        seed=args.seed,
    )
    print(
        " ".join(
            f"{k}={s[k]:.4f}"
            for k in ("clean_rms", "attacked_rms", "recovered_rms", "latency_cycles")
        )
    )
    return 0


def knowing_attackers(
    inputs, budgets, cfg_kw: dict, nshift: int = 4, seed: int = 0, period: int = P, log=print
) -> list[dict]:
    """Attackers that know the defense (Athalye et al. 2018; Tramèr et al. 2020), per budget.

    For each (β, γ): the plain attack and its error undefended / after the paper's and the
    fast delineation; (a) a rotor-synchronized speaker (moves with the shifts, so both
    delineations attribute it to the drone: recovered = attacked, no optimization needed);
    (b) PGD through the paper's delineation (it then targets the residual δ = σ(0)) and
    through the fast one (the recovered input does not depend on a steady speaker, so the
    gradient is zero); (c) a speaker that changes its signal between the L recording slots
    (nslot = L), optimized by expectation over the defender's random shift order.
    All errors are RMS (scaled units) against the truth.
    """
    from attacks.defense import fast_defense_map, random_order_sampler
    from attacks.perturbation import budget_scale
    from attacks.pgd import PGDConfig, evaluate, universal_pgd

    N = inputs.clean.shape[0]
    scale = budget_scale(inputs.clean)
    H = transfer_on_grid(inputs.transfer, N, torch.tensor(inputs.speaker, dtype=torch.float64))
    shifts = choose_shifts(nshift, period, seed)
    fast = fast_defense_map(shifts, period)
    rows = []

    def pgd(beta, gamma, defense=None, nslot=1):
        cfg = PGDConfig(beta=beta, gamma=gamma, nslot=nslot, seed=seed, **cfg_kw)
        r = universal_pgd(
            inputs.model,
            inputs.clean,
            inputs.yaw,
            inputs.truth,
            H,
            scale,
            cfg,
            inputs.speaker,
            defense=defense,
        )
        dt = inputs.clean.dtype
        return torch.tensor(r.a, dtype=dt), None if r.b is None else torch.tensor(r.b, dtype=dt)

    def misfit(a, b):
        # fast-delineation LS misfit per sample for one random order of the shifts
        from attacks.defense import delineate_fast_recordings

        sig = perturbations(a, b, H, inputs.clean.shape[-1])
        order = np.random.default_rng(seed + 5).permutation(nshift)
        recs = torch.stack(
            [
                torch.roll(inputs.clean, -shifts[o], -1) + sig[l % sig.shape[0]]
                for l, o in enumerate(order)
            ]
        )
        return delineate_fast_recordings(recs, [shifts[o] for o in order], period).residual

    def ev(a, b, defense):
        return evaluate(
            inputs.model,
            inputs.clean,
            inputs.yaw,
            inputs.truth,
            H,
            a,
            b,
            scale,
            defense=defense,
            seed=seed,
        )

    for beta, gamma in budgets:
        a, b = pgd(beta, gamma)
        e_paper, e_fast = ev(a, b, paper_defense_map), ev(a, b, fast)
        ap, bp = pgd(beta, gamma, defense=paper_defense_map)
        af, bf = pgd(beta, gamma, defense=fast)
        eot_train = fast_defense_map(shifts, period, random_order_sampler(nshift, seed + 1))
        ae, be = pgd(beta, gamma, defense=eot_train, nslot=nshift)
        eot_eval = fast_defense_map(shifts, period, random_order_sampler(nshift, seed + 999))
        row = {
            "beta": beta,
            "gamma": gamma,
            "clean_rms": e_paper["clean_rms"],
            "attacked_rms": e_paper["attacked_rms"],
            "paper_recovered_rms": e_paper["defended_rms"],
            "fast_recovered_rms": e_fast["defended_rms"],
            "sync_recovered_rms": e_paper["attacked_rms"],
            "adaptive_paper_rms": ev(ap, bp, paper_defense_map)["defended_rms"],
            "adaptive_fast_rms": ev(af, bf, fast)["defended_rms"],
            "eot_slots_fast_rms": ev(ae, be, eot_eval)["defended_rms"],
            "steady_misfit_median": float(misfit(a, b).median()),
            "eot_misfit_median": float(misfit(ae, be).median()),
        }
        log(json.dumps(row))
        rows.append(row)
    return rows


def knowing_table(rows: list[dict]) -> str:
    """Markdown table of `knowing_attackers` rows."""
    cols = [
        ("attacked_rms", "undefended"),
        ("paper_recovered_rms", "paper"),
        ("fast_recovered_rms", "fast"),
        ("sync_recovered_rms", "(a) sync, both"),
        ("adaptive_paper_rms", "(b) through paper"),
        ("adaptive_fast_rms", "(b) through fast"),
        ("eot_slots_fast_rms", "(c) EOT slots vs fast"),
    ]
    lines = [
        "| β | γ | clean | "
        + " | ".join(c[1] for c in cols)
        + " | LS misfit, steady | LS misfit, (c) |",
        "|---" * (len(cols) + 5) + "|",
    ]
    for r in rows:
        lines.append(
            f"| {r['beta']:g} | {r['gamma']:g} | {r['clean_rms']:.4f} | "
            + " | ".join(f"{r[c]:.4f}" for c, _ in cols)
            + f" | {r['steady_misfit_median']:.1e} | {r['eot_misfit_median']:.1e} |"
        )
    return "\n".join(lines)
