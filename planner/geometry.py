"""Device geometry: every number of the mechanism, loaded and checked from one TOML file.

A lab with the CAD replaces the file, never the code; so the loader refuses anything
inconsistent with a message that names the offending field.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from schemas.fields import FieldError, Fields, parse_toml

LEGS = ("A", "B", "C")
DEFAULT_GEOMETRY_NAME = "qspm_standin.toml"


class GeometryError(FieldError):
    """A geometry file that cannot describe a real device; `field` names the culprit."""

    kind = "geometry"


@dataclass(frozen=True)
class LinkSolid:
    """An arc-shaped link swept at `radius_mm` around O."""

    name: str
    segment: str  # proximal | distal | platform
    legs: tuple[str, ...]  # one leg, or the two platform joints it joins
    radius_mm: float
    section_mm: tuple[float, float]


@dataclass(frozen=True)
class RadialSolid:
    """A cylinder along an axis through O (motor housing, handle shaft)."""

    name: str
    body: str
    axis: str  # u_A | u_B | u_C | ee_z
    from_mm: float
    to_mm: float
    radius_mm: float


@dataclass(frozen=True)
class Geometry:
    """The parsed, validated geometry. Arrays are (3, 3) with one row per leg."""

    source: str
    sha256: str
    name: str
    base_axes: np.ndarray
    intermediate_axes_home: np.ndarray
    platform_axes: np.ndarray
    alpha1: np.ndarray  # rad
    alpha2: np.ndarray  # rad
    joint_offsets: np.ndarray  # rad
    theta2c_offset: float  # rad
    ee_offset_zxz: np.ndarray  # rad
    mode_signs: np.ndarray  # (8, 3) of +-1
    operating_mode: int
    workspace_centre: np.ndarray  # rad
    workspace_lower: np.ndarray  # rad, in P_r
    workspace_upper: np.ndarray  # rad, in P_r
    eta_threshold: float
    joint_lower: np.ndarray  # rad
    joint_upper: np.ndarray  # rad
    margin_mm: float
    arc_segments_per_90deg: int
    links: tuple[LinkSolid, ...]
    radials: tuple[RadialSolid, ...]
    aspect_resolution: float  # rad
    extra: dict = field(default_factory=dict)

    @property
    def q_home(self) -> np.ndarray:
        """Joint reading at model angle zero: the isotropic home, Q_C in the default file."""
        return self.joint_offsets.copy()


def default_geometry_path() -> Path:
    return Path(str(resources.files("planner") / "data" / DEFAULT_GEOMETRY_NAME))


def _get(table: dict, key: str, prefix: str):
    return Fields(table, prefix, GeometryError).get(key)


def _vectors(table: dict, key: str, prefix: str) -> np.ndarray:
    """Three unit vectors (normalised exactly)."""
    arr = Fields(table, prefix, GeometryError).array(key, (3, 3), "3 vectors of 3 numbers")
    norms = np.linalg.norm(arr, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        raise GeometryError(prefix + key, f"vectors must be unit length, norms are {norms.round(6).tolist()}")
    return arr / norms[:, None]


def _triple(table: dict, key: str, prefix: str, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    return Fields(table, prefix, GeometryError).array(key, (3,), "3 numbers", lo, hi)


def _number(table: dict, key: str, prefix: str, lo: float | None = None, hi: float | None = None) -> float:
    return float(Fields(table, prefix, GeometryError).number(key, lo, hi))


def _interval(table: dict, key: str, prefix: str) -> tuple[float, float]:
    return Fields(table, prefix, GeometryError).interval(key)


def _parse_links(raw: list, prefix: str) -> tuple[LinkSolid, ...]:
    out = []
    names = set()
    for k, item in enumerate(raw):
        p = f"{prefix}[{k}]."
        name = str(_get(item, "name", p))
        if name in names:
            raise GeometryError(p + "name", f"duplicate solid name {name!r}")
        names.add(name)
        segment = _get(item, "segment", p)
        if segment not in ("proximal", "distal", "platform"):
            raise GeometryError(p + "segment", f"must be proximal, distal or platform, got {segment!r}")
        if segment == "platform":
            legs = tuple(_get(item, "between", p))
            if len(legs) != 2 or not set(legs) <= set(LEGS) or legs[0] == legs[1]:
                raise GeometryError(p + "between", f"must name two different legs of {LEGS}")
        else:
            leg = _get(item, "leg", p)
            if leg not in LEGS:
                raise GeometryError(p + "leg", f"must be one of {LEGS}, got {leg!r}")
            legs = (leg,)
        radius = _number(item, "radius_mm", p, lo=0.0)
        sec = _get(item, "section_mm", p)
        if not isinstance(sec, list) or len(sec) != 2 or any(float(s) <= 0 for s in sec):
            raise GeometryError(p + "section_mm", "expected two positive numbers [width, height]")
        if max(float(s) for s in sec) >= radius:
            raise GeometryError(p + "section_mm", "section larger than the link radius")
        out.append(LinkSolid(name, segment, legs, radius, (float(sec[0]), float(sec[1]))))
    return tuple(out)


def _parse_radials(raw: list, prefix: str, taken: set[str]) -> tuple[RadialSolid, ...]:
    out = []
    for k, item in enumerate(raw):
        p = f"{prefix}[{k}]."
        name = str(_get(item, "name", p))
        if name in taken:
            raise GeometryError(p + "name", f"duplicate solid name {name!r}")
        taken.add(name)
        axis = _get(item, "axis", p)
        if axis not in ("u_A", "u_B", "u_C", "ee_z"):
            raise GeometryError(p + "axis", f"must be u_A, u_B, u_C or ee_z, got {axis!r}")
        body = _get(item, "body", p)
        expected = "platform" if axis == "ee_z" else "base"
        if body != expected:
            raise GeometryError(p + "body", f"a solid along {axis} belongs to {expected!r}, got {body!r}")
        r0 = _number(item, "from_mm", p, lo=0.0)
        r1 = _number(item, "to_mm", p, lo=r0)
        rad = _number(item, "radius_mm", p, lo=0.0)
        out.append(RadialSolid(name, body, axis, r0, r1, rad))
    return tuple(out)


def _parse_kinematics(kin: dict) -> dict:
    """Axes, link angles (checked against the axes at home), offsets."""
    u = _vectors(kin, "base_axes", "kinematics.")
    w0 = _vectors(kin, "intermediate_axes_home", "kinematics.")
    v0 = _vectors(kin, "platform_axes", "kinematics.")
    a1 = np.radians(_triple(kin, "alpha1_deg", "kinematics.", lo=0.0, hi=180.0))
    a2 = np.radians(_triple(kin, "alpha2_deg", "kinematics.", lo=0.0, hi=180.0))
    tol = 1e-6
    got_a1 = np.arccos(np.clip(np.sum(u * w0, axis=1), -1, 1))
    if np.any(np.abs(got_a1 - a1) > tol):
        raise GeometryError(
            "kinematics.alpha1_deg",
            f"angle(u_i, w_i at home) is {np.degrees(got_a1).round(4).tolist()} deg, not the declared link angles",
        )
    got_a2 = np.arccos(np.clip(np.sum(w0 * v0, axis=1), -1, 1))
    if np.any(np.abs(got_a2 - a2) > tol):
        raise GeometryError(
            "kinematics.alpha2_deg",
            f"angle(w_i at home, v_i) is {np.degrees(got_a2).round(4).tolist()} deg: the home pose is not assembled",
        )
    return dict(
        base_axes=u,
        intermediate_axes_home=w0,
        platform_axes=v0,
        alpha1=a1,
        alpha2=a2,
        joint_offsets=np.radians(_triple(kin, "joint_offsets_deg", "kinematics.")),
        theta2c_offset=math.radians(_number(kin, "theta2c_offset_deg", "kinematics.")),
        ee_offset_zxz=np.radians(_triple(kin, "ee_offset_zxz_deg", "kinematics.")),
    )


def _parse_modes(modes: dict) -> dict:
    signs = np.asarray(_get(modes, "signs", "modes."))
    if signs.shape != (8, 3) or not np.all(np.isin(signs, (-1, 1))):
        raise GeometryError("modes.signs", "expected 8 triples of +1/-1 (one per working mode)")
    if len({tuple(s) for s in signs.tolist()}) != 8:
        raise GeometryError("modes.signs", "the 8 working modes must have distinct sign triples")
    operating = _get(modes, "operating", "modes.")
    if not isinstance(operating, int) or not 1 <= operating <= 8:
        raise GeometryError("modes.operating", f"must be a mode number 1..8, got {operating!r}")
    return dict(mode_signs=signs.astype(float), operating_mode=operating)


def _parse_workspace(ws: dict) -> dict:
    centre = np.radians(_triple(ws, "centre_zxz_deg", "workspace."))
    bounds = [_interval(ws, k, "workspace.") for k in ("psi_r_deg", "theta_r_deg", "phi_r_deg")]
    ws_lo = np.radians([b[0] for b in bounds])
    ws_hi = np.radians([b[1] for b in bounds])
    if np.any(ws_lo > 0) or np.any(ws_hi < 0):
        raise GeometryError("workspace", "W_app must contain its own centre (P_r = 0)")
    eta_thr = _number(ws, "eta_threshold", "workspace.", lo=0.0, hi=1.0)
    return dict(workspace_centre=centre, workspace_lower=ws_lo, workspace_upper=ws_hi, eta_threshold=eta_thr)


def _parse_joints(joints: dict, offsets: np.ndarray) -> dict:
    jl = np.radians(_triple(joints, "lower_deg", "joints."))
    ju = np.radians(_triple(joints, "upper_deg", "joints."))
    if np.any(jl >= ju):
        raise GeometryError("joints", "lower_deg must be below upper_deg for every joint")
    if np.any(ju - jl > 2 * math.pi + 1e-9):
        raise GeometryError("joints", "a joint range wider than 360 deg makes angles ambiguous")
    if np.any(offsets < jl) or np.any(offsets > ju):
        raise GeometryError("kinematics.joint_offsets_deg", "the home joint reading lies outside the joint box")
    return dict(joint_lower=jl, joint_upper=ju)


def _parse_collision(col: dict) -> dict:
    margin = _number(col, "margin_mm", "collision.", lo=0.0)
    nseg = _get(col, "arc_segments_per_90deg", "collision.")
    if not isinstance(nseg, int) or not 1 <= nseg <= 90:
        raise GeometryError("collision.arc_segments_per_90deg", "must be an integer 1..90")
    links = _parse_links(_get(col, "links", "collision."), "collision.links")
    radials = _parse_radials(_get(col, "radial", "collision."), "collision.radial", {lk.name for lk in links})
    return dict(margin_mm=margin, arc_segments_per_90deg=nseg, links=links, radials=radials)


def _parse_resolution(asp: dict, jl: np.ndarray, ju: np.ndarray) -> float:
    res_deg = _number(asp, "resolution_deg", "aspect.", lo=0.0)
    span = np.degrees(ju - jl)
    if res_deg > 10 or np.any(np.abs(span / res_deg - np.round(span / res_deg)) > 1e-6):
        raise GeometryError("aspect.resolution_deg", "must be <= 10 and divide every joint range evenly")
    return math.radians(res_deg)


def parse_geometry(text: str, source: str = "<string>") -> Geometry:
    """Parse and validate geometry TOML text, one table at a time."""
    doc = parse_toml(text, GeometryError)
    meta = _get(doc, "meta", "")
    if meta.get("schema_version") != 1:
        raise GeometryError("meta.schema_version", f"unsupported version {meta.get('schema_version')!r}, expected 1")
    kin = _parse_kinematics(_get(doc, "kinematics", ""))
    joints = _parse_joints(_get(doc, "joints", ""), kin["joint_offsets"])
    return Geometry(
        source=source,
        sha256=hashlib.sha256(text.encode()).hexdigest(),
        name=str(meta.get("name", "unnamed")),
        **kin,
        **_parse_modes(_get(doc, "modes", "")),
        **_parse_workspace(_get(doc, "workspace", "")),
        **joints,
        **_parse_collision(_get(doc, "collision", "")),
        aspect_resolution=_parse_resolution(_get(doc, "aspect", ""), joints["joint_lower"], joints["joint_upper"]),
    )


def load_geometry(path: str | Path | None = None) -> Geometry:
    """Load a geometry file (the default stand-in when `path` is None)."""
    p = Path(path) if path is not None else default_geometry_path()
    try:
        text = p.read_text()
    except OSError as exc:
        raise GeometryError("<file>", f"cannot read {p}: {exc.strerror}") from None
    return parse_geometry(text, source=str(p))
