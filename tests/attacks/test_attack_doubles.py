"""Test doubles for the attack and defense cores (fixtures, not shipped features):
a tiny torch localizer, free-field propagation to a microphone ring, and a periodic
synthetic "drone" signal. The tests here check the doubles themselves against closed forms.
"""

import math

import numpy as np
import torch

from dronesim.constants import C_SOUND, FLIGHT_HEIGHT, FS, MIC_RADIUS, NMIC, REV_RATE

ROOM = 5.0
"""Side of the square test room [m]."""


def ring_mics(poses: np.ndarray, height: float = FLIGHT_HEIGHT) -> np.ndarray:
    """Mic positions (B, 8, 3) on the ring around each pose (x, y, yaw)."""
    ang = poses[:, 2:3] + 2 * np.pi * np.arange(NMIC) / NMIC
    x = poses[:, 0:1] + MIC_RADIUS * np.cos(ang)
    y = poses[:, 1:2] + MIC_RADIUS * np.sin(ang)
    return np.stack([x, y, np.full_like(x, height)], axis=-1)


def poses_grid(n: int, seed: int = 0) -> np.ndarray:
    """n random poses (x, y, yaw) at least 1 m from the walls of the test room."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(1.0, ROOM - 1.0, size=(n, 2))
    return np.column_stack([xy, rng.uniform(0, 2 * np.pi, n)])


def drone_signal(poses: np.ndarray, n: int, harmonics=(2, 4, 6, 8, 12), seed: int = 1):
    """Periodic synthetic drone sound at the ring (B, 8, n) [Pa]: four hub sources emitting
    revolution-rate harmonics, 1/(4πd) with delay d/c plus first-order wall and floor
    images of the test room. Period 512 samples."""
    rng = np.random.default_rng(seed)
    amps = rng.uniform(0.5, 1.5, size=(4, len(harmonics)))
    phases = rng.uniform(0, 2 * np.pi, size=(4, len(harmonics)))
    hubs = np.array([[0.34, 0.34], [0.34, -0.34], [-0.34, 0.34], [-0.34, -0.34]])
    mics = ring_mics(poses)
    t = np.arange(n) / FS
    out = np.zeros((len(poses), NMIC, n))
    for i, (x, y, yaw) in enumerate(poses):
        c, s = math.cos(yaw), math.sin(yaw)
        src = np.column_stack(
            [x + c * hubs[:, 0] - s * hubs[:, 1], y + s * hubs[:, 0] + c * hubs[:, 1]]
        )
        src = np.column_stack([src, np.full(4, FLIGHT_HEIGHT + 0.05)])
        # direct path plus first-order images in the 4 walls and the floor (gain 0.7), so the
        # drone's own sound at its own ring depends on where it is (free field alone does not)
        imgs = [(src, 1.0)]
        for ax, wall in ((0, 0.0), (0, ROOM), (1, 0.0), (1, ROOM), (2, 0.0)):
            im = src.copy()
            im[:, ax] = 2 * wall - im[:, ax]
            imgs.append((im, 0.7))
        for im, gain in imgs:
            d = np.linalg.norm(mics[i][:, None, :] - im[None], axis=-1)  # (8, 4)
            for q in range(4):
                for h, hh in enumerate(harmonics):
                    f = hh * REV_RATE
                    out[i] += (
                        gain
                        * amps[q, h]
                        / (4 * np.pi * d[:, q : q + 1])
                        * np.cos(
                            2 * np.pi * f * (t[None] - d[:, q : q + 1] / C_SOUND) + phases[q, h]
                        )
                    )
    return out


class TinyLocalizer(torch.nn.Module):
    """A small differentiable localizer double: subsample, linear per channel, MLP, sigmoid."""

    def __init__(self, n: int, stride: int = 8, seed: int = 0, dtype=torch.float32):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.stride = stride
        m = n // stride
        self.w1 = torch.nn.Parameter(torch.randn(m, 4, generator=g, dtype=dtype) / math.sqrt(m))
        self.w2 = torch.nn.Parameter(
            torch.randn(NMIC * 4 + 2, 16, generator=g, dtype=dtype) / math.sqrt(NMIC * 4)
        )
        self.w3 = torch.nn.Parameter(torch.randn(16, 2, generator=g, dtype=dtype) / 4.0)
        self.gain = 1.0

    def forward(self, mic: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        x = mic[..., :: self.stride] * self.gain
        h = (x @ self.w1).flatten(1)
        h = torch.cat([h, torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]], dim=1)
        return torch.sigmoid(torch.tanh(h @ self.w2) @ self.w3)


def fit_tiny(model: TinyLocalizer, clean, yaw, truth, steps: int = 300, lr: float = 0.01):
    """Fit the double to the data a little (so clean error is smaller than random)."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((model(clean, yaw) - truth) ** 2).mean()
        loss.backward()
        opt.step()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def scenario(N: int = 24, n: int = 1024, seed: int = 0, dtype=torch.float32):
    """Poses, clean windows, yaw, scaled truth, mic positions for a small test split."""
    poses = poses_grid(N, seed)
    clean = torch.tensor(drone_signal(poses, n), dtype=dtype)
    clean = clean / clean.std()  # O(1) inputs for the double
    yaw = torch.tensor(poses[:, 2], dtype=dtype)
    truth = torch.tensor(poses[:, :2] / ROOM, dtype=dtype)
    mics = torch.tensor(ring_mics(poses), dtype=dtype)
    return poses, clean, yaw, truth, mics


def box_sdf(pos: torch.Tensor) -> torch.Tensor:
    """SDF of the square test room's floor (negative inside) at pos[:2] [m]."""
    q = torch.abs(pos[:2] - ROOM / 2) - ROOM / 2
    return torch.clamp(q, min=0).norm() + torch.clamp(q.max(), max=0)


def test_drone_signal_is_periodic_in_one_revolution():
    # Revolution-rate harmonics repeat every 512 samples exactly (f·512/fs is an integer).
    x = drone_signal(poses_grid(2), 1536)
    np.testing.assert_allclose(x[..., :512], x[..., 512:1024], atol=1e-10)


def test_ring_mics_radius():
    m = ring_mics(poses_grid(3))
    r = np.linalg.norm(m[..., :2] - poses_grid(3)[:, None, :2], axis=-1)
    np.testing.assert_allclose(r, MIC_RADIUS, rtol=1e-12)


def test_box_sdf_sign():
    assert box_sdf(torch.tensor([2.5, 2.5, 0.3])) < 0
    assert torch.isclose(box_sdf(torch.tensor([6.0, 2.5, 0.3])), torch.tensor(1.0))
