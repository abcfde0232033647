"""The paper's published numbers (Pacheco Quinones et al., Machines 13:858, 2025), in one place:
the Ex3 start points (Table 1), the workspace centre, and the results we compare against
(Table 2 plan times, Table 3 settling times and residuals). Degrees, as printed."""

from __future__ import annotations

import numpy as np

TABLE1_DEG = np.array([[-71.4, 16.1, -74.4], [-29.3, -32.1, -72.7], [-59.4, 10.8, -52.0], [-89.3, 36.1, -97.4]])
Q_C_DEG = np.array([-45.0, 11.9, -101.9])

TABLE2_MS = {  # plan time, (mean, std) ms
    "ex1": {"direct": (6.99, 1.30), "cis_or_trans": (8.17, 1.67), "general": (7.12, 2.01)},
    "ex2": {"direct": (6.89, 0.57), "cis_or_trans": (7.48, 2.09), "general": (7.22, 2.39)},
}

TABLE3 = {  # settling t_s,5 (s) per joint, residual mean error (deg) per joint
    1: {"settling_s": [4.5, 3.9, 4.9], "residual_deg": [0.68, 0.01, 0.19]},
    2: {"settling_s": [5.0, 7.0, 5.3], "residual_deg": [-0.28, 0.10, -0.32]},
    3: {"settling_s": [4.6, 4.4, 7.8], "residual_deg": [0.89, 0.27, 0.71]},
    4: {"settling_s": [6.8, 5.2, 4.2], "residual_deg": [0.86, -0.12, -0.17]},
    "avg": {"settling_s": [5.2, 5.1, 5.6], "residual_deg": [0.54, 0.07, 0.10]},
}
