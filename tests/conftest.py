"""Fixtures shared by the test packages (tests/dronesim, tests/acoustics, tests/attacks,
tests/integration): the repository's paths, the shipped model, tiny rooms, random source
models, the quadrotor and a one-thread torch setting. Test doubles, not shipped features.

The test folders have no `__init__.py` on purpose: as packages, `tests/attacks` (etc.) would
shadow the project's packages of the same name. Test files are imported by their basename,
so each basename is unique across folders; a file that needs another's doubles imports it by
its full name (`from tests.attacks.test_attack_doubles import ...`)."""

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The repository's root (the directory holding the packages)."""

BOX_FLOOR = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]])
"""The base work's square floor [m] (4, 2)."""


def _random_source_model(rng, nsrc=2, harmonics=(2, 4, 6, 8, 10), spread=0.05):
    """A RotorSourceModel with `nsrc` random sources (offsets ~ N(0, spread²) [m], normal
    amplitudes, uniform phases) on the given shaft harmonics; draws offsets, amps, phases
    from `rng` in that order."""
    from acoustics.sources import RotorSourceModel

    h = np.asarray(harmonics)
    return RotorSourceModel(
        offsets=rng.normal(size=(nsrc, 3)) * spread,
        harmonics=h,
        amps=rng.normal(size=(nsrc, h.size)),
        phases=rng.uniform(-np.pi, np.pi, size=(nsrc, h.size)),
    )


def _box_room(walls=0.3, floor=0.2, ceiling=0.4, name="room"):
    """The 5 m x 5 m x 3 m shoebox with the given energy absorption coefficients."""
    from acoustics.rooms import Room

    return Room(name, BOX_FLOOR.copy(), 3.0, walls, floor, ceiling)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository's root: subprocesses run there (`python -m ...` finds the packages)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def shipped_model() -> Path:
    """The shipped small localizer of the built-in room `room` (assets/models)."""
    from assets import ASSETS_DIR

    return ASSETS_DIR / "models" / "room_small.pt"


@pytest.fixture(scope="session")
def random_source_model():
    """`random_source_model(rng, nsrc=2, harmonics=(2, 4, 6, 8, 10), spread=0.05)`: a
    RotorSourceModel drawn from `rng` (offsets, amps, phases in that order)."""
    return _random_source_model


@pytest.fixture(scope="session")
def box_room():
    """`box_room(walls=0.3, floor=0.2, ceiling=0.4, name="room")`: the base work's 5 m x 5 m
    x 3 m shoebox with those energy absorption coefficients."""
    return _box_room


@pytest.fixture(scope="module")
def quad():
    """The quadrotor of assets (MJCF), loaded once per module."""
    from dronesim.model import load_quadrotor

    return load_quadrotor()


@pytest.fixture(scope="module")
def one_torch_thread():
    """Torch on one intra-op thread for a module, restored afterwards: tiny tensors gain
    nothing from threads, and on a shared 2-core machine two threads per process thrash
    (10x slower). Use with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
