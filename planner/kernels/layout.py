"""The geometry's flat layout every kernel reads: built in Python (flatten_geometry), read
back in compiled code (_geometry) and for checks (geometry_fields)."""

from __future__ import annotations

import numpy as np
from numba import njit

# The geometry's one layout: two flat buffers, gf (float64) and gi (int64), read back by
# _geometry alone. gf holds GEO_FIXED's fields in this order, then sol_f (3 per solid) and
# pair_slack (1 per pair); gi holds n_solids, n_pairs, then sol_i (5 per solid) and pairs
# (2 per pair). Two buffers, not a tuple of 17 arrays: numba unboxes every argument of a call
# from Python, and types a tuple of arrays anew on every call.
GEO_FIXED = (
    ("u", (3, 3)),  # base axes, rows per leg A, B, C
    ("w0", (3, 3)),  # intermediate axes at model angle 0
    ("uxw0", (3, 3)),  # u x w0 (Rodrigues term)
    ("uw0", (3,)),  # u . w0
    ("v0", (3, 3)),  # platform axes in the platform frame
    ("cos_a2", (3,)),  # cos of the distal link angles
    ("offsets", (3,)),  # joint zero offsets, rad
    ("ee_off", (3, 3)),  # platform -> end-effector rotation
    ("mode_signs", (3,)),  # sign triple of the operating mode
    ("ws", (3, 3)),  # W_app: centre, lower, upper (relative pose)
    ("jbox", (2, 3)),  # joint box: lower, upper
    ("eta_thr", ()),
    ("margin", ()),  # clearance margin, mm
)
GEO_VARIABLE = (
    ("sol_i", 5),  # per solid: kind_a, leg_a, kind_b, leg_b, n_segments (-1: radial)
    ("sol_f", 3),  # per solid: arc radius or from, to, capsule radius (mm)
    ("pairs", 2),  # per checked pair: its two solids
    ("pair_slack", 1),  # per checked pair: arc-radial bound slack, NaN where not bounded
)
GEO_FIELDS = tuple(name for name, _ in GEO_FIXED) + tuple(name for name, _ in GEO_VARIABLE)
_SIZES = tuple(int(np.prod(shape)) for _, shape in GEO_FIXED)  # (a scalar: 1)
_OFF = tuple(int(x) for x in np.concatenate([[0], np.cumsum(_SIZES)]))  # where each fixed field starts
GEO_FLOAT_FIXED = _OFF[-1]


@njit(cache=True, inline="always")
def _geometry(gf, gi):
    """The geometry's fields (GEO_FIELDS, in that order) as views of the flat buffers: the one
    place that reads the layout."""
    n_sol, n_pairs = gi[0], gi[1]
    s = GEO_FLOAT_FIXED
    sol_i = gi[2 : 2 + 5 * n_sol].reshape((n_sol, 5))
    pairs = gi[2 + 5 * n_sol : 2 + 5 * n_sol + 2 * n_pairs].reshape((n_pairs, 2))
    sol_f = gf[s : s + 3 * n_sol].reshape((n_sol, 3))
    pair_slack = gf[s + 3 * n_sol : s + 3 * n_sol + n_pairs]
    o = _OFF
    return (
        gf[o[0] : o[1]].reshape((3, 3)),
        gf[o[1] : o[2]].reshape((3, 3)),
        gf[o[2] : o[3]].reshape((3, 3)),
        gf[o[3] : o[4]],
        gf[o[4] : o[5]].reshape((3, 3)),
        gf[o[5] : o[6]],
        gf[o[6] : o[7]],
        gf[o[7] : o[8]].reshape((3, 3)),
        gf[o[8] : o[9]],
        gf[o[9] : o[10]].reshape((3, 3)),
        gf[o[10] : o[11]].reshape((2, 3)),
        gf[o[11]],
        gf[o[12]],
        sol_i,
        sol_f,
        pairs,
        pair_slack,
    )


def flatten_geometry(fields: dict[str, np.ndarray | float]) -> tuple[np.ndarray, np.ndarray]:
    """The named fields (GEO_FIELDS) in the one layout: (gf, gi). Shapes are checked against
    GEO_FIXED and GEO_VARIABLE, so a field out of place is an error here, not a wrong number
    in a kernel."""
    if set(fields) != set(GEO_FIELDS):
        raise ValueError(f"geometry fields {sorted(set(fields) ^ set(GEO_FIELDS))} do not match the layout")
    for name, shape in GEO_FIXED:
        if np.shape(fields[name]) != shape:
            raise ValueError(f"geometry field {name} has shape {np.shape(fields[name])}, the layout {shape}")
    n_sol, n_pairs = len(fields["sol_i"]), len(fields["pairs"])
    for name, width in GEO_VARIABLE:
        rows = n_sol if name.startswith("sol_") else n_pairs
        if np.size(fields[name]) != rows * width:
            raise ValueError(f"geometry field {name} has {np.size(fields[name])} numbers, the layout {rows * width}")
    gf = np.concatenate(
        [np.asarray(fields[n], dtype=float).ravel() for n, _ in GEO_FIXED]
        + [np.asarray(fields["sol_f"], dtype=float).ravel(), np.asarray(fields["pair_slack"], dtype=float)]
    )
    gi = np.concatenate([[n_sol, n_pairs], np.asarray(fields["sol_i"]).ravel(), np.asarray(fields["pairs"]).ravel()])
    return np.ascontiguousarray(gf), np.ascontiguousarray(gi, dtype=np.int64)


def geometry_fields(gf: np.ndarray, gi: np.ndarray) -> dict[str, np.ndarray]:
    """The fields by name, read back through the kernels' own accessor."""
    return dict(zip(GEO_FIELDS, _geometry(gf, gi), strict=True))
