"""The motion bounds shared by the path certifier and the aspect's certified cells.

Clearance: a joint step dq moves a point at radius r of a proximal link by at most
r*|dq|_inf (the link, arc included, turns rigidly about its fixed base axis u_i by dq_i) and
a point of a platform-attached solid by at most r*sigma_max(J)*|dq|_2 (the platform turns
rigidly by at most that angle); a point inside a distal arc, whose two end axes both move,
moves at most twice its end points' motion. So every point of every moving solid at radius
<= r_max moves at most r_max*K*|dq|_2, K = 2*max(1, SIGMA_SAFETY*s_J), with s_J the largest
sigma_max(J) sampled where J changes by at most SIGMA_RATIO (the 1.25 covers the change
between samples), and two solids approach each other by at most
    rate = 2 * r_max * K   (mm per rad of |dq|_2).
The path certifier uses the same argument per checked pair (pair_rate_coefficients): the
sum of the pair's own two reaches, each in its own kind (a proximal link's r_max with no
sigma factor, a platform solid's r_max and a distal arc's 2 r_max times M = max(1, w)), so
a pair with a static base solid, a proximal link or a short link needs fewer samples. Along
one interval a proximal link moves with its own joint's step alone, r_max |dq_i|
(pair_joint_rate_coefficients): the certifier takes that instead of r_max |dq|_2.

w bounds how fast the platform turns along one interval of a path (turn_rate). The motion
there has one direction d (a unit vector: every interval lies on one segment), so the
platform turns at |J(q) d|, not at sigma_max(J(q)), which is the worst direction's rate.
Where J changes by less than (SIGMA_SAFETY - 1) * s_J inside the interval (the premise of
the sigma_max bound too: SIGMA_SAFETY * s_J = s_J + that change), |J(q) d| is at most
    w = max(|J(a) d|, |J(b) d|) + (SIGMA_SAFETY - 1) * s_J   <=   SIGMA_SAFETY * s_J
(|J d| and sigma_max(J) are both 1-Lipschitz in J), with s_J the larger sigma_max of its
ends. On the Ex1 paths' samples |J d| is 0.6 sigma_max at the median, so w is 0.7 of the
sigma_max bound there, and the certifier takes a quarter fewer samples on cis and geodesic
paths, a ninth on direct ones. tests/planner/test_certify.py holds every pair's clearance change to
its rate, and the platform's turn to w, on random steps.

Certified cells (planner/aspect.py builds them, planner/certify.py uses them): every point q
of a cell (the closed box of half-width res/2 around its centre c) is within the half
diagonal h = sqrt(3)/2 * res of c. A cell is certified when all 26 neighbours are A3 cells,
sigma_max(J) varies by at most SIGMA_RATIO over the 27 centres (s_J their largest), and
    clearance_p(c) - rate_p * h        >= margin     for every checked pair p
(the bound above over |q - c|_2 <= h, per pair as the path certifier applies it: rate_p is
the pair's two reaches times max(1, SIGMA_SAFETY * s_J), at most the one-for-all rate), and
    eta(c)       - SIGMA_SAFETY * L_eta * h  >= eta_thr
    pose margin to W_app's faces at c - SIGMA_SAFETY * L_pose * h >= 0
where L_eta and L_pose are the largest difference quotients of eta and of each relative pose
angle between c and its 26 neighbours (1 to sqrt(3) cells away, finer than the certifier's
2-degree samples), with the same 1.25 margin the certifier puts on sigma_max(J) between its
samples. Every state of a certified cell is then valid with the full clearance margin (the
certifier's samples keep the full margin too, the continuous motion between them margin/2),
and its assembly branch is the cell's, found by continuation from Q_C. tests/planner/test_cells.py
holds this to the exact checker on 10 000 random segments re-checked every 0.02 degrees.
"""

from __future__ import annotations

import math

import numpy as np

SIGMA_SAFETY = 1.25
SIGMA_RATIO = 1.1  # the certifier splits intervals whose ends' sigma_max(J) differ by more


def clearance_rate(r_max: float, sigma_max: float) -> float:
    """How fast (mm per rad of |dq|_2) two solids can approach where sigma_max(J) <= sigma_max."""
    return 2.0 * r_max * 2.0 * max(1.0, SIGMA_SAFETY * sigma_max)


def turn_rate(j_a: np.ndarray, j_b: np.ndarray, direction: np.ndarray, sigma_max: np.ndarray) -> np.ndarray:
    """w above for intervals (N,): the Jacobians at their ends (N, 3, 3), their unit
    directions (N, 3) and the larger sigma_max(J) of their ends (N,). The reference of the
    certifier's compiled _turn_rate."""
    along = np.maximum(
        np.linalg.norm(np.einsum("nij,nj->ni", j_a, direction), axis=1),
        np.linalg.norm(np.einsum("nij,nj->ni", j_b, direction), axis=1),
    )
    return along + (SIGMA_SAFETY - 1.0) * sigma_max


def half_diagonal(resolution: float) -> float:
    """The largest L2 distance from a cell's centre to a point of the cell (rad)."""
    return 0.5 * math.sqrt(3.0) * resolution


def solid_reach(solid) -> tuple[float, float]:
    """How far (mm per rad of |dq|_2) a point of one solid can move, as (a part that does
    not grow with sigma_max(J), a part to multiply by M = max(1, SIGMA_SAFETY * s_J)): 0 for
    the base; r_max for a proximal link (it turns about its fixed axis by one joint's step);
    r_max * M for a platform solid (it turns with the platform); 2 r_max * M inside a distal
    arc (twice its end points' motion)."""
    if solid.body == "base":
        return 0.0, 0.0
    if solid.body.startswith("proximal_"):
        return solid.r_max, 0.0
    if solid.body == "platform":
        return 0.0, solid.r_max
    return 0.0, (2.0 if solid.kind == "arc" else 1.0) * solid.r_max


def pair_rate_coefficients(collision) -> list[tuple[float, float]]:
    """Per checked pair, the rate at which its two solids can approach, as (joint part,
    part times M): the rate is joint + platform * M mm per rad of |dq|_2. The distance between
    two solids shrinks at most by the sum of their points' motions, so this is the argument
    above applied to each pair; it never exceeds the one-for-all 2 * r_max * 2 * M
    (clearance_rate). The per-joint split summed (pair_joint_rate_coefficients): a cell,
    unlike an interval, has no direction, so all of a pair's proximal reach counts."""
    return [(float(row[:3].sum()), float(row[3])) for row in pair_joint_rate_coefficients(collision)]


def pair_joint_rate_coefficients(collision) -> np.ndarray:
    """Per checked pair, its rate split by what moves (n_pairs, 4): the reach of the pair's
    proximal links per joint A, B, C, then the platform part (times M). Along an interval
    the path certifier moves joint i by |dq_i| exactly (every interval lies on one segment),
    and proximal link i turns rigidly about its fixed axis by that much, so its points move
    at most r_max |dq_i|: the pair approaches by at most sum_i c_i |dq_i| + c_p M |dq|_2,
    never more than pair_rate_coefficients' (joint + platform M) |dq|_2, since |dq_i| <=
    |dq|_2. (A cell has no direction: the cells keep the sum.)"""
    out = np.zeros((len(collision.pairs), 4))
    for p, (a, b) in enumerate(collision.pairs):
        for k in (a, b):
            solid = collision.solids[k]
            joint, platform = solid_reach(solid)
            if joint:
                out[p, "ABC".index(solid.body[-1])] += joint
            out[p, 3] += platform
    return out


def moving_r_max(collision) -> float:
    """The largest radius (mm) of a point of a moving solid."""
    return max(s.r_max for s in collision.solids if s.body != "base")
