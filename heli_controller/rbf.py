"""Gaussian radial-basis network, paper eqs. (5)-(6).

``Psi_i(phi) = exp(-|phi - mu_i|^2 / b_i^2)``, i = 1..n  (eq. 6).

The paper's input vector is garbled in print; we use (docs/design.md section 3)
``phi = [X1, X2, yd, yd', yd'']`` (q = 10 inputs).  Centres: ``mu_i = c_i * ones(q)`` with
``c_i`` in {-1.2, -0.8, ..., 1.2} (7 nodes, the "diagonal" layout) and width ``b = 0.5``.
The "grid" layout places one node at every point of the Cartesian product of the
``c_i`` over the chosen input coordinates (the others centred at 0): 7^k nodes for k inputs.
"""

from __future__ import annotations

import itertools

import numpy as np

from heli_common.errors import ConfigError

PAPER_CENTERS = (-1.2, -0.8, -0.4, 0.0, 0.4, 0.8, 1.2)
PAPER_WIDTH = 0.5
N_INPUTS = 10
LAYOUTS = ("diagonal", "grid")
#: Most RBF nodes a network may have: each control step costs O(nodes * inputs), and a grid
#: grows as len(centres) ** len(grid inputs) (10 centres over 5 inputs: 100000 nodes).
MAX_RBF_NODES = 10_000


def rbf_input(x: np.ndarray, yd: np.ndarray, yd_dot: np.ndarray, yd_ddot: np.ndarray) -> np.ndarray:
    """Network input ``phi = [X1, X2, yd, yd', yd'']``, shape ``(..., 10)``."""
    return np.concatenate([x, yd, yd_dot, yd_ddot], axis=-1)


class RBFNetwork:
    """Gaussian RBF layer with fixed centres ``mu`` ``(n, q)`` and widths ``b`` ``(n,)``."""

    def __init__(self, centers: np.ndarray, widths: np.ndarray | float):
        centers = np.asarray(centers, dtype=float)
        if centers.ndim != 2 or centers.shape[0] < 1:
            raise ConfigError(f"rbf centres: expected shape (n, q) with n >= 1, got {centers.shape}")
        widths = np.broadcast_to(np.asarray(widths, dtype=float), centers.shape[:1]).copy()
        if not np.all(np.isfinite(widths)) or np.any(widths <= 0):
            raise ConfigError(f"rbf_width: expected positive finite numbers, got {widths}")
        self.centers = centers
        self.widths = widths
        self._inv_b2 = 1.0 / (widths * widths)
        self._mu_sq = np.sum(centers * centers, axis=1)

    @property
    def n_nodes(self) -> int:
        return self.centers.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.centers.shape[1]

    def __call__(self, phi: np.ndarray) -> np.ndarray:
        """``Psi(phi)`` of eq. (6), shape ``(..., n)``."""
        # |phi - mu_i|^2 = |phi|^2 - 2 phi.mu_i + |mu_i|^2, one matrix product for all nodes.
        d2 = np.sum(phi * phi, axis=-1, keepdims=True) - 2.0 * (phi @ self.centers.T) + self._mu_sq
        return np.exp(-np.maximum(d2, 0.0) * self._inv_b2)

    @classmethod
    def from_layout(
        cls,
        centers_1d=PAPER_CENTERS,
        width: float = PAPER_WIDTH,
        layout: str = "diagonal",
        grid_inputs=(0, 1),
        n_inputs: int = N_INPUTS,
    ) -> RBFNetwork:
        """Build the paper's diagonal layout or a grid over ``grid_inputs``."""
        c = np.asarray(centers_1d, dtype=float)
        n_grid = len(grid_inputs) if layout == "grid" else 1
        nodes = len(c) ** n_grid  # before anything is allocated
        if nodes > MAX_RBF_NODES:
            shape = f"{len(c)} centres" + (f" ** {n_grid} grid inputs" if layout == "grid" else "")
            raise ConfigError(f"rbf_centers: expected at most {MAX_RBF_NODES} RBF nodes, got {shape} = {nodes} nodes")
        if layout == "diagonal":
            mu = c[:, None] * np.ones((1, n_inputs))
        elif layout == "grid":
            idx = [int(i) for i in grid_inputs]
            if not idx or len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= n_inputs:
                raise ConfigError(
                    f"rbf_grid_inputs: expected distinct input indices in [0, {n_inputs - 1}], "
                    f"got {list(grid_inputs)}"
                )
            mu = np.zeros((len(c) ** len(idx), n_inputs))
            for row, point in enumerate(itertools.product(c, repeat=len(idx))):
                mu[row, idx] = point
        else:
            raise ConfigError(f"rbf_layout: expected one of {', '.join(LAYOUTS)}, got {layout!r}")
        return cls(mu, width)
