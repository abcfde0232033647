"""The geometry file: the default loads; broken or inconsistent files name the bad field."""

from __future__ import annotations

import re

import numpy as np
import pytest

from planner.geometry import GeometryError, default_geometry_path, load_geometry, parse_geometry

DEFAULT_TEXT = default_geometry_path().read_text()


def test_default_geometry_has_paper_numbers(geometry):
    assert np.allclose(np.degrees(geometry.joint_offsets), [-45.0, 11.9, -101.9])
    assert np.allclose(np.degrees(geometry.ee_offset_zxz), [135.0, 54.7, 0.0])
    assert geometry.operating_mode == 3
    assert geometry.eta_threshold == 0.02
    assert np.allclose(np.degrees(geometry.aspect_resolution), 1.0)


def test_hash_follows_content():
    a = parse_geometry(DEFAULT_TEXT)
    b = parse_geometry(DEFAULT_TEXT.replace("margin_mm = 2.0", "margin_mm = 2.5"))
    assert a.sha256 != b.sha256
    assert b.margin_mm == 2.5


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("base_axes = [[1.0, 0.0, 0.0]", "base_axes = [[2.0, 0.0, 0.0]", "kinematics.base_axes"),
        ("alpha1_deg = [90.0, 90.0, 90.0]", "alpha1_deg = [80.0, 90.0, 90.0]", "kinematics.alpha1_deg"),
        ("alpha2_deg = [90.0, 90.0, 90.0]", "alpha2_deg = [90.0, 90.0, 70.0]", "kinematics.alpha2_deg"),
        (
            "joint_offsets_deg = [-45.0, 11.9, -101.9]",
            "joint_offsets_deg = [-45.0, 11.9]",
            "kinematics.joint_offsets_deg",
        ),
        ("  [-1, -1, -1],\n", "  [1, 1, 1],\n", "modes.signs"),
        ("operating = 3", "operating = 9", "modes.operating"),
        ("theta_r_deg = [-50.0, 55.0]", "theta_r_deg = [55.0, -50.0]", "workspace.theta_r_deg"),
        ("eta_threshold = 0.02", "eta_threshold = 1.5", "workspace.eta_threshold"),
        ("margin_mm = 2.0", "margin_mm = -1.0", "collision.margin_mm"),
        ("resolution_deg = 1.0", "resolution_deg = 7.0", "aspect.resolution_deg"),
        ("schema_version = 1", "schema_version = 2", "meta.schema_version"),
        ('axis = "ee_z"', 'axis = "ee_y"', "collision.radial[3].axis"),
        ("lower_deg = [-225.0, -168.1, -281.9]", "lower_deg = [-225.0, 200.0, -281.9]", "joints"),
    ],
)
def test_bad_field_is_named(old, new, field):
    assert old in DEFAULT_TEXT
    with pytest.raises(GeometryError) as err:
        parse_geometry(DEFAULT_TEXT.replace(old, new, 1))
    assert err.value.field == field
    assert field in str(err.value)


def test_missing_section_and_bad_toml():
    cut = re.sub(r"\[workspace\].*?\[joints\]", "[joints]", DEFAULT_TEXT, flags=re.S)
    with pytest.raises(GeometryError, match="workspace"):
        parse_geometry(cut)
    with pytest.raises(GeometryError, match="not valid TOML"):
        parse_geometry("this is = = not toml")


def test_unreadable_file(tmp_path):
    with pytest.raises(GeometryError, match="cannot read"):
        load_geometry(tmp_path / "nope.toml")
