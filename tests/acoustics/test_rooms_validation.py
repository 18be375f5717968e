"""Room files load, and bad rooms are refused with a ValueError naming the problem."""

import json

import numpy as np
import pytest

from acoustics.rooms import (
    BUILTIN_ROOMS,
    Room,
    check_inside,
    clamp_inside,
    load_room,
    pose_grid,
    room_from_dict,
    room_sdf,
    room_sdf_torch,
)
from dronesim.constants import MIC_RADIUS


def _d(floor, **kw):
    d = {"name": "t", "floor": floor, "height": 3.0, "absorption": 0.2}
    d.update(kw)
    return d


def test_builtins_load():
    for name in BUILTIN_ROOMS:
        r = load_room(name)
        assert isinstance(r, Room) and r.name == name and r.area > 0
    base = load_room("room")
    assert base.is_rectangle and base.height == 3.0
    np.testing.assert_array_equal(base.bbox[0], [0, 0])
    np.testing.assert_array_equal(base.bbox[1], [5, 5])
    assert not load_room("apartment").is_rectangle


def test_user_file(tmp_path):
    p = tmp_path / "mine.json"
    p.write_text(json.dumps(_d([[0, 0], [2, 0], [2, 3], [0, 3]])))
    r = load_room(p)
    assert r.name == "t" and r.area == pytest.approx(6.0)


def test_clockwise_is_reversed():
    r = room_from_dict(_d([[0, 0], [0, 3], [2, 3], [2, 0]]))
    x, y = r.floor[:, 0], r.floor[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) == pytest.approx(6.0)


@pytest.mark.parametrize(
    "d,msg",
    [
        (_d([[0, 0], [2, 2], [2, 0], [0, 2]]), "not simple"),
        (_d([[0, 0], [2, 0], [2, 0], [0, 2]]), "repeated vertex"),
        (_d([[0, 0], [1, 1], [2, 2]]), "zero area"),
        (_d([[0, 0], [2, 0], [2, 2]], absorption=1.0), "absorption_walls"),
        (
            _d([[0, 0], [2, 0], [2, 2]], absorption={"walls": 0.1, "floor": -0.1, "ceiling": 0}),
            "absorption_floor",
        ),
        (_d([[0, 0], [2, 0], [2, 2]], height=0.0), "height"),
        (_d([[0, 0], [4, 0], [4, 4], [2, 0.0 + 4], [2, -1]]), "not simple"),
        ({"floor": [[0, 0], [1, 0], [1, 1]]}, "missing"),
    ],
)
def test_bad_rooms_refused(d, msg):
    with pytest.raises(ValueError, match=msg):
        room_from_dict(d)


def test_unknown_room():
    with pytest.raises(ValueError, match="unknown room"):
        load_room("no-such-room")


def test_check_inside():
    r = load_room("apartment")
    np.testing.assert_array_equal(check_inside(r, [5.5, 7.0, 1.5], "speaker"), [5.5, 7.0, 1.5])
    with pytest.raises(ValueError, match="speaker .* outside room 'apartment'"):
        check_inside(r, [2.0, 7.0, 1.5], "speaker")  # in the notch between the bays
    with pytest.raises(ValueError, match="outside"):
        check_inside(r, [5.5, 7.0, 2.8], "speaker")  # above the 2.7 m ceiling


def test_sdf_closed_form():
    r = load_room("room")
    # inside the 5 m square the SDF is minus the distance to the nearest wall
    pts = np.array([[2.5, 2.5], [1.0, 4.0], [6.0, 2.5], [6.0, 7.0]])
    np.testing.assert_allclose(room_sdf(r, pts), [-2.5, -1.0, 1.0, np.hypot(1, 2)], atol=1e-12)
    # 3D: floor/ceiling count; outside corner region combines both
    p3 = np.array([[2.5, 2.5, 0.5], [2.5, 2.5, 2.0], [6.0, 2.5, 4.0]])
    np.testing.assert_allclose(room_sdf(r, p3), [-0.5, -1.0, np.hypot(1, 1)], atol=1e-12)
    # the notch of the apartment: point (2, 7) is 2 m above the living bay's top wall y = 5
    a = load_room("apartment")
    assert room_sdf(a, np.array([[2.0, 7.0]]))[0] == pytest.approx(2.0)


def test_sdf_torch_matches_numpy_and_gradcheck():
    import torch

    r = load_room("apartment")
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 11, 50), rng.uniform(-1, 9, 50), rng.uniform(-1, 4, 50)])
    for dim in (2, 3):
        t = torch.tensor(pts[:, :dim], dtype=torch.float64, requires_grad=True)
        np.testing.assert_allclose(
            room_sdf_torch(r, t).detach().numpy(), room_sdf(r, pts[:, :dim]), atol=1e-12
        )
        assert torch.autograd.gradcheck(lambda x: room_sdf_torch(r, x), (t[:8],))


def test_pose_grid():
    r = load_room("room")
    g = pose_grid(r, spacing=0.25, norient=4, margin=0.1)
    lim = MIC_RADIUS + 0.1
    # square room: centres exactly the grid points with lim <= x, y <= 5 - lim
    ax = np.arange(0, 5.0001, 0.25)
    ax = ax[(ax >= lim) & (ax <= 5 - lim)]
    assert g.shape == (ax.size**2 * 4, 3)
    assert np.all(room_sdf(r, g[:, :2]) <= -lim)
    np.testing.assert_allclose(np.unique(g[:, 2]), np.arange(4) * np.pi / 2)
    a = load_room("apartment")
    ga = pose_grid(a, spacing=0.2, norient=2)
    assert ga.shape[0] > 0 and np.all(room_sdf(a, ga[:, :2]) <= -(MIC_RADIUS + 0.1))
    with pytest.raises(ValueError, match="spacing"):
        pose_grid(r, spacing=0)


def test_uniform_poses():
    """Inside with the grid's clearance, the requested yaws, n exactly, a function of the
    seed alone, and spread: every quarter of the room's box that admits the ring holds
    poses (apartment: L-shaped)."""
    from acoustics.rooms import uniform_poses

    a = load_room("apartment")
    p = uniform_poses(a, 500, seed=3, norient=8)
    assert p.shape == (500, 3)
    assert np.all(room_sdf(a, p[:, :2]) <= -(MIC_RADIUS + 0.1))
    k = p[:, 2] / (2 * np.pi / 8)
    np.testing.assert_allclose(k, np.round(k), atol=1e-12)
    assert set(np.round(k).astype(int)) == set(range(8))
    np.testing.assert_array_equal(p, uniform_poses(a, 500, seed=3, norient=8))
    assert not np.array_equal(p, uniform_poses(a, 500, seed=4, norient=8))
    # off the grid: no position on a 0.1 m grid point
    assert np.all(np.abs(p[:, :2] / 0.1 - np.round(p[:, :2] / 0.1)) > 1e-9)
    g = pose_grid(a, spacing=0.5, norient=1)[:, :2]
    lo, hi = np.asarray(a.bbox[0]), np.asarray(a.bbox[1])
    mid = 0.5 * (lo + hi)
    for qx in (0, 1):
        for qy in (0, 1):

            def quarter(xy, qx=qx, qy=qy):
                return ((xy[:, 0] >= mid[0]) == bool(qx)) & ((xy[:, 1] >= mid[1]) == bool(qy))

            assert quarter(p[:, :2]).any() == quarter(g).any()
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="n >= 1"):
            uniform_poses(a, bad)


@pytest.mark.parametrize("name", BUILTIN_ROOMS)
def test_clamp_inside_is_the_nearest_admissible_point(name):
    """Against brute force: the nearest point of a 1 cm grid of the region with the
    clearance. Every grid point is admissible, so the clamp is never farther than the
    grid's best; the grid's best is within one cell diagonal (14.2 mm) of the region's
    nearest point."""
    room = load_room(name)
    lo, hi = np.asarray(room.bbox[0]), np.asarray(room.bbox[1])
    c = MIC_RADIUS + 0.02
    xs, ys = np.arange(lo[0], hi[0], 0.01), np.arange(lo[1], hi[1], 0.01)
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    g = g[room_sdf(room, g) <= -c]
    pts = np.random.default_rng(3).uniform(lo - 0.5, hi + 0.5, size=(30, 2))
    for p in pts:
        q = clamp_inside(room, p, c)
        assert room_sdf(room, q[None])[0] <= -c + 1e-9
        best = np.sqrt(np.min(np.sum((g - p) ** 2, axis=1)))
        assert best - 0.0142 <= np.linalg.norm(q - p) <= best + 1e-9
        if room_sdf(room, p[None])[0] <= -c:
            assert np.array_equal(q, p)  # an admissible point stays where it is


def test_clamp_inside_refuses():
    room = load_room("room")
    with pytest.raises(ValueError, match="2 finite coordinates"):
        clamp_inside(room, [np.nan, 1.0], 0.5)
    with pytest.raises(ValueError, match="clearance"):
        clamp_inside(room, [1.0, 1.0], -1.0)
    with pytest.raises(ValueError, match="no point 10"):
        clamp_inside(room, [1.0, 1.0], 10.0)
