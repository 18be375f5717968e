"""Warp kernels: shaft-angle histories -> point-source signals.

Backward is enabled on purpose: the torch bridge (acoustics/synth_torch.py) replays these
kernels on a `wp.Tape` to get gradients w.r.t. shaft angles, amplitudes and phases.
"""

import warp as wp

wp.set_module_options({"enable_backward": True})


@wp.kernel
def _source_signals(
    # Model:
    spin: wp.array(dtype=wp.float64),
    harmonics: wp.array(dtype=wp.float64),
    amps: wp.array2d(dtype=wp.float64),
    phases: wp.array2d(dtype=wp.float64),
    # In:
    theta: wp.array2d(dtype=wp.float64),
    # Out:
    x_out: wp.array2d(dtype=wp.float64),
):
    """x_out[r*nsrc + q, t] += Σ_h amps[q,h] cos(harmonics[h]·s_r·θ_r(t) + phases[q,h]).

    x_out must be zeroed. Accumulating into the output array (not a loop-carried local)
    keeps the adjoint of the dynamic harmonic loop correct.
    """
    j, t = wp.tid()
    nsrc = amps.shape[0]
    r = j // nsrc
    q = j - r * nsrc
    psi = spin[r] * theta[r, t]
    for h in range(harmonics.shape[0]):
        x_out[j, t] += amps[q, h] * wp.cos(harmonics[h] * psi + phases[q, h])


@wp.kernel
def _source_signals_grad_theta(
    # Model:
    spin: wp.array(dtype=wp.float64),
    harmonics: wp.array(dtype=wp.float64),
    amps: wp.array2d(dtype=wp.float64),
    phases: wp.array2d(dtype=wp.float64),
    # In:
    theta: wp.array2d(dtype=wp.float64),
    gx: wp.array2d(dtype=wp.float64),
    # Out:
    g_theta_out: wp.array2d(dtype=wp.float64),
):
    """Adjoint of `_source_signals` w.r.t. θ alone (the model's amplitudes and phases
    frozen): g_θ[r,t] = -Σ_q gx[r*nsrc+q, t] Σ_h amps[q,h]·h·s_r·sin(h·s_r·θ_r(t) +
    phases[q,h]). One thread per (r, t), no atomics."""
    r, t = wp.tid()
    nsrc = amps.shape[0]
    sr = spin[r]
    psi = sr * theta[r, t]
    acc = wp.float64(0.0)
    for q in range(nsrc):
        g = gx[r * nsrc + q, t]
        for h in range(harmonics.shape[0]):
            acc -= g * amps[q, h] * harmonics[h] * wp.sin(harmonics[h] * psi + phases[q, h])
    g_theta_out[r, t] = acc * sr
