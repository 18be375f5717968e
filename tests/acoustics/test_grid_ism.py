"""The gridded image sum (acoustics.grid_ism) against the direct sum (acoustics.shoebox_torch):
values, gradients, grid sizes, the dataset's use of it, and the CUDA kernel against the CPU
one. Tolerances: the CPU path (W = 11, float64) is ~3e-11 of max|H| (module docstring's
table: 2.0e-11 at σ = 2.8), so 1e-9 leaves a margin of 30x; CUDA (W = 7, float32 grid)
3.7e-7 from the kernel plus float32 rounding: 5e-6."""

import numpy as np
import pytest
import torch

from acoustics import grid_ism, shoebox_torch
from acoustics.dataset import DatasetConfig, PoseDataset
from acoustics.rooms import Room, load_room
from acoustics.sources import load_default_source_model
from dronesim.constants import C_SOUND, FS, P

ROOM = load_room("room")


def _points(room, n, rng, margin=0.3):
    lo, hi = room.bbox
    return np.c_[
        rng.uniform(lo[0] + margin, hi[0] - margin, n),
        rng.uniform(lo[1] + margin, hi[1] - margin, n),
        rng.uniform(margin, room.height - margin, n),
    ]


def _direct(room, src, mic, bins, order):
    return shoebox_torch.transfer_torch(room, src, mic, bins * FS / P, order, C_SOUND)


@pytest.mark.parametrize("order", [0, 1, 5, 11])
@pytest.mark.parametrize("bins", [np.arange(0, 710), np.array([3, 17, 18, 19, 400, 1200])])
def test_matches_direct_sum(order, bins):
    rng = np.random.default_rng(order)
    src = torch.tensor(_points(ROOM, 3, rng))
    mic = torch.tensor(_points(ROOM, 4, rng))
    got = grid_ism.transfer_bins_torch(ROOM, src, mic, bins, order)
    want = _direct(ROOM, src, mic, bins, order)
    assert got.dtype == torch.complex128 and got.shape == want.shape
    err = (got - want).abs().max() / want.abs().max()
    assert err < 1e-9, float(err)


def test_batch_axis_equals_one_call_per_sample():
    rng = np.random.default_rng(7)
    src = torch.tensor(_points(ROOM, 6, rng)).reshape(2, 3, 3)
    mic = torch.tensor(_points(ROOM, 4, rng)).reshape(2, 2, 3)
    bins = np.arange(5, 300)
    got = grid_ism.transfer_bins_torch(ROOM, src, mic, bins, 4)
    for b in range(2):
        one = grid_ism.transfer_bins_torch(ROOM, src[b], mic[b], bins, 4)
        assert torch.equal(got[b], one)


def test_another_shoebox_off_the_origin():
    box = Room("box", np.array([[1.0, -2.0], [4.2, -2.0], [4.2, 3.5], [1.0, 3.5]]), 2.6,
               absorption_walls=0.05, absorption_floor=0.3, absorption_ceiling=0.6)  # fmt: skip
    assert grid_ism.supports(box, np.arange(700))
    assert not grid_ism.supports(load_room("office"), np.arange(700))  # an L-shaped floor
    rng = np.random.default_rng(3)
    src, mic = torch.tensor(_points(box, 2, rng)), torch.tensor(_points(box, 2, rng))
    bins = np.arange(10, 700, 7)
    got = grid_ism.transfer_bins_torch(box, src, mic, bins, 9)
    want = _direct(box, src, mic, bins, 9)
    assert (got - want).abs().max() / want.abs().max() < 1e-9


def test_gradient_is_the_direct_sums_and_matches_finite_differences():
    rng = np.random.default_rng(11)
    src0 = torch.tensor(_points(ROOM, 2, rng))
    mic0 = torch.tensor(_points(ROOM, 3, rng))
    bins = np.array([4, 30, 250, 700])
    w = torch.randn(
        2, 3, bins.size, dtype=torch.complex128, generator=torch.Generator().manual_seed(0)
    )

    def loss(fn, s, m):
        return (fn(s, m) * w).real.sum()

    grads = []
    for fn in (
        lambda s, m: grid_ism.transfer_bins_torch(ROOM, s, m, bins, 3),
        lambda s, m: _direct(ROOM, s, m, bins, 3),
    ):
        s, m = src0.clone().requires_grad_(), mic0.clone().requires_grad_()
        loss(fn, s, m).backward()
        grads.append((s.grad, m.grad))
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-10, atol=0)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-10, atol=0)
    # float64 gradcheck of the gridded forward against its own finite differences
    s = src0[:1].clone().requires_grad_()
    m = mic0[:2]
    assert torch.autograd.gradcheck(
        lambda s_: torch.view_as_real(grid_ism.transfer_bins_torch(ROOM, s_, m, bins, 2)),
        (s,), eps=1e-6, atol=1e-8, rtol=1e-6,
    )  # fmt: skip


def test_grid_size_keeps_the_oversampling_and_refuses_bins_past_nyquist():
    for kmax in (1, 20, 300, 726, 1400):
        mr = grid_ism.grid_size(kmax)
        assert mr >= 2 * grid_ism.SIGMA_MIN * kmax and mr >= 64
        assert mr / 2 < max(64, 2 * grid_ism.SIGMA_MIN * kmax)  # the smallest such grid
    assert grid_ism.grid_size(726) == P
    with pytest.raises(ValueError, match="bins must lie in"):
        grid_ism.grid_size(P // 2 + 1)
    assert not grid_ism.supports(ROOM, np.arange(P // 2 + 1))  # grid > the CUDA kernel's
    assert not grid_ism.supports(load_room("apartment"), np.arange(100))  # a polygon
    with pytest.raises(ValueError, match="width"):
        grid_ism.GridTransfer(ROOM, 2, width=1)
    assert not grid_ism.supports(ROOM, np.arange(100), order=65)  # past the axis tables
    with pytest.raises(ValueError, match="batch sizes differ"):
        grid_ism.GridTransfer(ROOM, 1)(torch.zeros(2, 1, 3), torch.zeros(1, 1, 3), [1])
    with pytest.raises(ValueError, match="kernel must be"):
        grid_ism.GridTransfer(ROOM, 1, kernel="float")
    # a fixed grid: period·2^j, fine enough for the largest bin
    assert grid_ism.check_grid_points(8192, 1462) == 8192
    assert grid_ism.max_bin(8192) == 1462 and grid_ism.max_bin(P) == 731
    for mr, kmax, match in ((8192, 1463, "too coarse"), (6000, 10, "period"), (32, 1, "period")):
        with pytest.raises(ValueError, match=match):
            grid_ism.check_grid_points(mr, kmax)
    assert grid_ism.supports(ROOM, np.arange(1464), grid_points=8192) is False
    assert grid_ism.supports(ROOM, np.arange(1463), grid_points=8192)
    src, mic = torch.tensor([[[1.0, 2.0, 1.5]]]), torch.tensor([[[3.0, 2.5, 1.0]]])
    gt = grid_ism.GridTransfer(ROOM, 2)
    fine = gt(src.double(), mic.double(), np.arange(5, 40), grid_points=8192)
    torch.testing.assert_close(fine, gt(src.double(), mic.double(), np.arange(5, 40)),
                               rtol=0, atol=1e-9 * fine.abs().max().item())  # fmt: skip


def test_kernel_transform_matches_a_dense_quadrature():
    w, beta = 7, grid_ism.BETA_PER_WIDTH * 7
    u = np.linspace(-w / 2, w / 2, 200001)
    phi = np.exp(beta * (np.sqrt(np.clip(1 - (2 * u / w) ** 2, 0, None)) - 1))
    for xi in (0.0, 0.05, 0.17):
        dense = np.trapezoid(phi * np.cos(2 * np.pi * xi * u), u)
        assert abs(grid_ism.kernel_hat(np.array([xi]), w, beta)[0] - dense) < 1e-7 * abs(dense)


def _dataset(transfer, order=4, device="cpu", dtype=torch.float64):
    poses = np.array([[2.0, 2.5, 0.3], [3.5, 2.0, -1.0], [2.8, 3.1, 2.0]])
    cfg = DatasetConfig(order=order, batch_size=3, fractions=(1.0, 0.0, 0.0), shuffle=False)
    amps = np.random.default_rng(0).uniform(-0.05, 0.05, (4, 10))
    return PoseDataset(ROOM, load_default_source_model(), "train", cfg, poses=poses,
                       amplitudes=amps, device=device, dtype=dtype, transfer=transfer)  # fmt: skip


def test_dataset_grid_equals_direct():
    g, d = _dataset("grid"), _dataset("direct")
    assert g.transfer_method == "grid" and d.transfer_method == "direct"
    (_, yg), (_, yd) = next(iter(g)), next(iter(d))
    assert (yg - yd).abs().max() < 1e-9 * yd.abs().max()
    assert _dataset("auto", order=1).transfer_method == "direct"  # 7 images: the FFT costs more
    assert _dataset("auto", order=6).transfer_method == "grid"
    with pytest.raises(ValueError, match="transfer must be"):
        _dataset("fast")
    apt = load_room("apartment")
    with pytest.raises(ValueError, match="shoebox"):
        PoseDataset(apt, load_default_source_model(), "train",
                    DatasetConfig(order=1, batch_size=1), poses=np.array([[5.0, 3.0, 0.0]]),
                    transfer="grid")  # fmt: skip


def gt_points(bins):
    return grid_ism.grid_size(int(np.max(bins)))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_shared_memory_kernel_matches_the_cpu():
    rng = np.random.default_rng(5)
    src = torch.tensor(_points(ROOM, 64, rng)).reshape(2, 32, 3)
    mic = torch.tensor(_points(ROOM, 16, rng)).reshape(2, 8, 3)
    cases = ((6, np.arange(0, 710)), (26, np.arange(0, 710)), (3, np.arange(2, 90)))
    for kernel in grid_ism.CUDA_KERNELS:
        for order, bins in cases:
            gt = grid_ism.GridTransfer(ROOM, order, kernel=kernel)
            cpu = gt(src, mic, bins)
            gpu = gt(src.cuda(), mic.cuda(), bins)
            assert gpu.dtype == torch.complex64
            err = (gpu.cpu().to(torch.complex128) - cpu).abs().max() / cpu.abs().max()
            assert err < 5e-6, (kernel, order, float(err))
            if kernel in ("fixed", "lean"):  # integer sums: the same bits in another batch
                one = gt(src[1:].cuda(), mic[1:].cuda(), bins, grid_points=gt_points(bins))
                both = gt(src.cuda(), mic.cuda(), bins, grid_points=gt_points(bins))
                assert torch.equal(one[0], both[1]), order
    # differentiable on CUDA: the exact gradient, on the device
    s = src[0, :2].cuda().requires_grad_()
    h = grid_ism.transfer_bins_torch(ROOM, s, mic[0].cuda(), np.arange(3, 200), 4)
    h.abs().sum().backward()
    s_cpu = src[0, :2].clone().requires_grad_()
    _direct(ROOM, s_cpu, mic[0], np.arange(3, 200), 4).abs().sum().backward()
    torch.testing.assert_close(s.grad.cpu(), s_cpu.grad, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_shipped_field_on_cuda_matches_the_cpu():
    from acoustics import naf

    rng = np.random.default_rng(9)
    src = torch.tensor(_points(ROOM, 16, rng, margin=0.8))
    mic = torch.tensor(_points(ROOM, 8, rng, margin=0.8))
    bins = np.arange(0, 710)
    cpu = naf.load_field("assets/naf/room.pt").double()
    gpu = naf.load_field("assets/naf/room.pt", device="cuda").double()
    with torch.no_grad():
        want = cpu(src, mic, bins)  # the ISM's NUFFT path
        got = gpu(src.cuda(), mic.cuda(), bins).cpu()
        batched = gpu(src.cuda()[None], mic.cuda()[None], bins)[0].cpu()
    assert (got - want).abs().max() / want.abs().max() < 5e-6
    # the default kernel's integer sums do not depend on the batch (float32 shared
    # atomics, the "tables" kernel, add in a varying order: 4.9e-7 of max|H| measured)
    if grid_ism.CUDA_KERNEL in ("fixed", "lean"):
        assert torch.equal(batched, got)
    assert (batched - got).abs().max() <= 5e-6 * got.abs().max()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_float32_dataset_takes_the_grid_and_matches_the_cpu():
    gpu = _dataset("auto", order=6, device="cuda", dtype=torch.float32)
    assert gpu.transfer_method == "grid"
    assert _dataset("auto", order=6, device="cuda").transfer_method == "direct"  # float64
    (_, yg), (_, yc) = next(iter(gpu)), next(iter(_dataset("direct", order=6)))
    assert (yg.cpu().double() - yc).abs().max() < 2e-5 * yc.abs().max()


def test_cuda_kernels_compile_to_ptx_on_any_machine(tmp_path):
    """The shipped CUDA kernels' generated code compiles for sm_90 without a GPU (Warp's
    NVRTC), and the two differ where they should (int32 vs float32 shared grid)."""
    import warp as wp

    from acoustics import grid_kernels as K

    wp.init()
    for kern, grid_decl in (
        (K._grid_fixed, "__shared__ int grid"),
        (K._grid_tables, "__shared__ float grid"),
        (K.lean_kernel(4096, 7, 16.8), "__shared__ int grid[4102]"),
        (K.lean_kernel(3 * 512, 5, 12.0), "__shared__ int grid[2052]"),
    ):
        d = tmp_path / kern.module.name
        wp.compile_aot_module(kern.module, arch=90, module_dir=str(d), use_ptx=True)
        src = "".join(f.read_text() for f in d.rglob("*.cu"))
        assert grid_decl in src
        assert list(d.rglob("*.ptx")), "no PTX written"


def test_ablation_variants_change_one_stage_each():
    """benchmarks/grid_ablate.py's variants: each differs from the shipped body in the stage
    it names, and `_snippet`'s defaults are the shipped kernels' bodies."""
    from acoustics import grid_kernels as K
    from benchmarks.grid_ablate import variant_snippets

    v = variant_snippets()
    assert v["full"] == K._snippet(True)
    assert K._snippet(True, bound="{default}", weight=None, add=None) == v["full"]
    assert "rsqrtf(d2)" in v["bound-rsqrt"] and "rsqrtf" not in v["full"]
    assert "1073741824.0f" not in v["no-bound"] and "1073741824.0f" in v["full"]
    assert "sqrtf((float)" in v["float-dist"]
    assert "__expf" not in v["const-tap"] and "__expf" in v["full"]
    assert "acc += v;" in v["no-atomic"] and "atomicAdd(&grid[t % mr], acc);" in v["no-atomic"]
    assert len(set(v.values())) == len(v)


def _phi(u, beta):
    q = np.clip(1.0 - u * u, 0.0, None)
    return np.where(q > 0.0, np.exp(beta * (np.sqrt(q) - 1.0)), 0.0)


@pytest.mark.parametrize("width", [5, 7])
def test_lean_kernel_polynomial_taps_follow_the_kernel(width):
    """`lean_kernel`'s float32 Horner taps against φ itself at the taps' offsets. The bound:
    2e^-β (a polynomial cannot follow φ's infinite slope at |u| = 1, where φ = e^-β) plus
    float32 rounding of a sum of magnitude ≤ 1 (1e-7)."""
    from acoustics import grid_kernels as K

    beta = grid_ism.BETA_PER_WIDTH * width
    e = np.random.default_rng(3).random(20000)
    got = K.horner_weights(K.horner_coefficients(width, beta), e)
    z = np.arange(width)[None, :] + 1 - width / 2 - e[:, None]
    err = np.abs(got - _phi(2.0 * z / width, beta)).max()
    assert err < 2.0 * np.exp(-beta) + 1e-7, err
    # one degree less is measurably worse: the degree is the lowest that reaches the floor
    worse = K.horner_weights(K.horner_coefficients(width, beta, K.HORNER_DEGREE[width] - 1), e)
    assert np.abs(worse - _phi(2.0 * z / width, beta)).max() > 1.3 * err


@pytest.mark.parametrize("mr", [4096, 3 * 512])
def test_lean_kernel_cells_fold_where_the_row_kernel_wraps(mr):
    """The NumPy twin of `lean_snippet`'s index arithmetic (one float64 floor, a mask or a
    corrected float32 quotient, a grid W − 1 points longer folded at the store) spreads
    images to the same cells with the same weights as `_grid_rows` (x mod mr first, every
    tap wrapped), delays over five periods and on cell edges included."""
    from acoustics import grid_kernels as K

    W = 7
    beta = grid_ism.BETA_PER_WIDTH * W
    rng = np.random.default_rng(mr)
    x = np.concatenate([rng.random(3000) * 5 * mr, np.arange(0, 5 * mr, mr / 8) + W / 2])
    a = rng.normal(size=x.size)
    # the row kernel
    want = np.zeros(mr)
    xr = x - mr * np.floor(x / mr)
    n0 = np.floor(xr - W / 2).astype(int) + 1
    for j in range(W):
        np.add.at(want, (n0 + j) % mr, a * _phi(2.0 * (n0 + j - xr) / W, beta))
    # the lean kernel's arithmetic
    xm = x - W / 2
    fl = np.floor(xm)
    n0 = fl.astype(int) + 1
    if mr & (mr - 1) == 0:
        c0 = n0 & (mr - 1)
    else:
        c0 = n0 - mr * np.floor(n0.astype(np.float32) * np.float32(1.0 / mr)).astype(int)
        c0 = np.where(c0 < 0, c0 + mr, c0)
        c0 = np.where(c0 >= mr, c0 - mr, c0)
    w = K.horner_weights(K.horner_coefficients(W, beta), (xm - fl).astype(np.float32))
    grid = np.zeros(mr + W - 1)
    for j in range(W):
        np.add.at(grid, c0 + j, a * w[:, j])
    got = grid[:mr].copy()
    got[: W - 1] += grid[mr:]
    assert np.abs(got - want).max() < (2.0 * np.exp(-beta) + 1e-7) * np.abs(a).sum()


def test_far_bound_holds_for_every_pair_in_the_box():
    """`grid_ism.far_bound` (the lean-farbound kernel's quantum): its order puts the 27 near
    images first and is a permutation; over random pairs in the box and at its corners the
    exact far sum Σ|g_i|/(4π d_i) never exceeds the bound, which is within 1.5× of the worst
    (1.33× measured at order 26: the quantum ~0.4 bit coarser than the exact pass's)."""
    from acoustics.shoebox import shoebox_lattice

    lat = shoebox_lattice(ROOM, 26)
    order, nnear, bound = grid_ism.far_bound(lat)
    n, L = lat.index[order], lat.size
    assert nnear == 27 and np.all(np.abs(n[:27]) <= 1)
    assert not np.any(np.all(np.abs(n[27:]) <= 1, axis=1))
    assert np.array_equal(np.sort(order), np.arange(lat.nimage))
    rng = np.random.default_rng(4)
    corners = np.array([[0, 0, 0], [1, 1, 1], [0, 1, 0], [1, 0, 1]]) * L
    src = np.concatenate([rng.random((300, 3)) * L, corners])
    mic = np.concatenate([rng.random((300, 3)) * L, corners[::-1]])
    g, far = lat.gains[order][27:], n[27:]
    worst = 0.0
    for x, y in zip(src, mic):
        c = np.where(far % 2 != 0, (far + 1) * L - x, far * L + x)
        worst = max(worst, float(np.sum(np.abs(g) / (4 * np.pi * np.linalg.norm(c - y, axis=1)))))
    assert worst <= bound < 1.5 * worst, (worst, bound)
