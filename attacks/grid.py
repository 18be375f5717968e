"""The paper's attack grid: its β × γ bounds (§4.1), the Table 2 noise cells, and the
cells' names (`dronesim attack-grid` runs them, `attacks.paper_compare` reads them)."""

BETAS = (0.01, 0.1, 0.5, 1.0)
"""The paper's amplitude bounds (§4.1)."""
GAMMAS = (0.1, 0.25, 0.5, 1.0, 2.0)
"""The paper's power bounds (§4.1)."""
NOISE_SIGMAS = (0.01, 0.025, 0.05, 0.075, 0.1)
"""The paper's Table 2 noise levels (σ / clean std)."""
NOISE_CELLS = ((0.1, 0.25), (0.5, 0.5), (1.0, 2.0))
"""The paper's Table 2 (β, γ) rows."""


def cell_key(location: str, beta: float, gamma: float, noise: float) -> str:
    """File-safe unique name of a cell."""
    return f"{location}_b{beta:g}_g{gamma:g}_n{noise:g}"


def grid_cells(betas, gammas, locations, noise_table: bool, base_noise: float = 0.0):
    """The cells to run: (location, beta, gamma, noise)."""
    cells = [(loc, b, g, base_noise) for loc in locations for b in betas for g in gammas]
    if noise_table:
        cells += [("fixed", b, g, s) for (b, g) in NOISE_CELLS for s in NOISE_SIGMAS]
    return cells
