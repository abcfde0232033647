"""Figures of the aspect: a PNG like the paper's Fig. 5 and an interactive HTML 3-D view."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.aspect import Aspect
from planner.geometry import Geometry
from planner.paper import TABLE1_DEG

MAX_POINTS_PNG = 25000
MAX_POINTS_HTML = 60000


def _boundary_points_deg(aspect: Aspect, limit: int, seed: int = 0) -> np.ndarray:
    cells = aspect.boundary_cells()
    if len(cells) > limit:
        cells = np.random.default_rng(seed).choice(cells, limit, replace=False)
    idx = np.stack(np.unravel_index(cells, aspect.shape), axis=1)
    return np.degrees(aspect.centre(idx))


def plot_aspect(aspect: Aspect, geometry: Geometry, out: str | Path) -> list[Path]:
    """Write <out>.png (3-D boundary of A3 plus slices through Q_C) and <out>.html."""
    out = Path(out)
    png = out if out.suffix.lower() == ".png" else out.with_suffix(".png")
    html = png.with_suffix(".html")
    png.parent.mkdir(parents=True, exist_ok=True)
    _png(aspect, geometry, png)
    _html(aspect, geometry, html)
    return [png, html]


def _png(aspect: Aspect, geometry: Geometry, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    home = np.degrees(geometry.q_home)
    pts = _boundary_points_deg(aspect, MAX_POINTS_PNG)

    fig = plt.figure(figsize=(13, 10))
    ax = fig.add_subplot(2, 2, 1, projection="3d")
    ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1.0, c=pts[:, 2], cmap="autumn", alpha=0.6, linewidths=0)
    lo, hi = pts.min(axis=0) - 5, pts.max(axis=0) + 5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.scatter(*home, s=60, c="k", marker="o", label="$Q_C$")
    ax.scatter(TABLE1_DEG[:, 0], TABLE1_DEG[:, 1], TABLE1_DEG[:, 2], s=50, c="tab:blue", marker="^", label="Table 1")
    ax.set_xlabel(r"$\theta_{1A}$ [°]")
    ax.set_ylabel(r"$\theta_{1B}$ [°]")
    ax.set_zlabel(r"$\theta_{1C}$ [°]")
    ax.set_title(r"Aspect $A_3$ (boundary cells), mode $m_3$")
    ax.legend(loc="upper left")

    for panel, axis in enumerate(range(3), start=2):
        _slice(fig.add_subplot(2, 2, panel), aspect, geometry, axis)
    fig.suptitle(
        f"qSPM aspect A3 — {len(aspect.cells):,} cells of {np.degrees(aspect.resolution):g}°, geometry {geometry.name}"
    )
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _slice(a2, aspect: Aspect, geometry: Geometry, axis: int) -> None:
    """One panel: the A3 grid cut through Q_C across `axis`."""
    home = np.degrees(geometry.q_home)
    home_idx = aspect.index_of(geometry.q_home[None])[0]
    names = [r"$\theta_{1A}$", r"$\theta_{1B}$", r"$\theta_{1C}$"]
    sl = [slice(None)] * 3
    sl[axis] = int(home_idx[axis])
    img = aspect.mask[tuple(sl)]
    others = [k for k in range(3) if k != axis]
    lo = np.degrees(aspect.lower[others])
    hi = lo + np.degrees(aspect.resolution) * (np.array(aspect.shape)[others] - 1)
    a2.imshow(img.T, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="Reds", vmin=0, vmax=1.4, aspect="equal")
    a2.plot(home[others[0]], home[others[1]], "ko")
    a2.set_xlabel(names[others[0]] + " [°]")
    a2.set_ylabel(names[others[1]] + " [°]")
    a2.set_title(f"slice {names[axis]} = {home[axis]:.1f}° through $Q_C$")
    rows = np.any(img, axis=1)
    cols = np.any(img, axis=0)
    if rows.any() and cols.any():
        r = np.flatnonzero(rows)
        c = np.flatnonzero(cols)
        step = np.degrees(aspect.resolution)
        a2.set_xlim(lo[0] + (r[0] - 5) * step, lo[0] + (r[-1] + 5) * step)
        a2.set_ylim(lo[1] + (c[0] - 5) * step, lo[1] + (c[-1] + 5) * step)


def _html(aspect: Aspect, geometry: Geometry, html: Path) -> None:
    import plotly.graph_objects as go

    home = np.degrees(geometry.q_home)
    hp = _boundary_points_deg(aspect, MAX_POINTS_HTML)
    fig3 = go.Figure(
        [
            go.Scatter3d(
                x=hp[:, 0],
                y=hp[:, 1],
                z=hp[:, 2],
                mode="markers",
                name="boundary of A3",
                marker={"size": 1.5, "color": hp[:, 2], "colorscale": "Reds", "opacity": 0.5},
            ),
            go.Scatter3d(
                x=[home[0]],
                y=[home[1]],
                z=[home[2]],
                mode="markers+text",
                name="Q_C",
                text=["Q_C"],
                marker={"size": 6, "color": "black"},
            ),
            go.Scatter3d(
                x=TABLE1_DEG[:, 0],
                y=TABLE1_DEG[:, 1],
                z=TABLE1_DEG[:, 2],
                mode="markers+text",
                name="Table 1",
                text=[f"trial {k + 1}" for k in range(4)],
                marker={"size": 5, "color": "blue", "symbol": "diamond"},
            ),
        ]
    )
    fig3.update_layout(
        title="qSPM aspect A3 (joint space, degrees)",
        scene={"xaxis_title": "θ1A [°]", "yaxis_title": "θ1B [°]", "zaxis_title": "θ1C [°]", "aspectmode": "data"},
    )
    fig3.write_html(html, include_plotlyjs=True, full_html=True)


def motion_figure(traces: list[dict], png: Path, trial: int = 1) -> Path:
    """One Table 1 trial's reset with each strategy: the position, velocity, acceleration and
    jerk of the joint that travels farthest, from the 200 Hz encoder feed through the
    benchmark's filter (qspm.bench.motion), one colour per strategy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qspm.bench.motion import FILTER_WINDOW_S, derivatives

    chosen = [tr for tr in traces if tr["trial"] == trial]
    if not chosen:
        raise ValueError(f"no trace of trial {trial}")
    q0 = chosen[0]["q"]
    joint = int(np.argmax(np.abs(q0[-1] - q0[0])))
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    labels = ("position [°]", "velocity [°/s]", "acceleration [°/s²]", "jerk [°/s³]")
    for tr in chosen:
        d = derivatives(np.unwrap(tr["seq"].astype(float), period=2**32), np.radians(tr["q"]))
        for ax, name in zip(axes, ("q", "v", "a", "j")):
            ax.plot(d["t"], np.degrees(d[name][:, joint]), label=tr["strategy"], lw=1.2)
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    axes[0].set_title(
        f"trial {trial}, joint θ1{'ABC'[joint]}: encoder feed (200 Hz), Savitzky-Golay {FILTER_WINDOW_S} s cubic"
    )
    axes[-1].set_xlabel("time from the reset request [s]")
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def scene_figure(feed, png: Path, aspect: Aspect | None = None) -> Path:
    """The scene's last state as the viz service draws it (a still, rendered with matplotlib
    from the same solids and points, not a Foxglove screenshot): the mechanism's capsules
    posed from the last reading, the closest pair in its clearance's colour, and joint space
    with A3's boundary (certified cells darker), the last path and the measured state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.rotations import quat_to_matrix
    from services.scene import clearance_colour

    q, r_ee = feed.q, feed.r_ee
    if q is None or r_ee is None:
        raise ValueError("no reading with a pose to draw")
    mech = feed.mechanism
    r = r_ee @ feed.ee_offset.T
    rot = quat_to_matrix(mech.solid_rotations(q, r))
    seg = np.einsum("sij,sej->sei", rot[mech.seg_solid], mech.home_segments) * 1e3  # mm
    clearance, pair = mech.closest(q, r)
    fig = plt.figure(figsize=(12, 5.6))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    for i, (p0, p1) in enumerate(seg):
        k = int(mech.seg_solid[i])
        near = pair is not None and k in pair
        colour = clearance_colour(clearance, mech.geometry.margin_mm) if near else mech.base_colour(k)
        ax.plot(
            *np.stack([p0, p1]).T, color=colour, linewidth=2 + 0.6 * mech.seg_radius[i] * 1e3, solid_capstyle="round"
        )
    names = " / ".join(mech.names[k] for k in pair) if pair else "none"
    ax.set_title(f"mechanism (mm); closest {names}: {clearance:.1f} mm")
    ax.set_box_aspect((1, 1, 1))
    lim = np.abs(seg).max()
    for setter in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
        setter(-lim, lim)
    _joint_space(fig.add_subplot(1, 2, 2, projection="3d"), feed, q, aspect)
    fig.suptitle("The viz service's scene, rendered with matplotlib from its own solids and points (not Foxglove)")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def _joint_space(js, feed, q: np.ndarray, aspect: Aspect | None) -> None:
    """The scene's joint space: A3's boundary (certified cells darker), the last path, the measured state."""
    home = feed.home
    if aspect is not None:
        from services.scene import boundary_cells

        cells, certified = boundary_cells(aspect)
        keep = np.random.default_rng(0).choice(len(cells), min(len(cells), 12000), replace=False)
        cells, certified = cells[keep], certified[keep]
        pts = np.degrees(aspect.centre(np.stack(np.unravel_index(cells, aspect.shape), axis=1)) - home)
        js.scatter(*pts[~certified].T, s=2, color="#8a8a8a", alpha=0.3, label="A3's boundary")
        js.scatter(*pts[certified].T, s=2, color="#3c8fd6", alpha=0.5, label="its certified cells' boundary")
    if feed.path is not None:
        js.plot(*np.degrees(feed.path - home).T, color="#1fb4e6", linewidth=2.5)
    js.scatter(*np.degrees(q - home), s=60, color="#ff8c00", depthshade=False)
    js.set_xlabel("θ1A − home (°)")
    js.set_ylabel("θ1B − home (°)")
    js.set_zlabel("θ1C − home (°)")
    js.set_title("joint space: A3's boundary, the path, the measured state")
    js.legend(loc="upper left", markerscale=4, fontsize=8)
