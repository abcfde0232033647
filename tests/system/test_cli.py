"""The `qspm` command line, run as a real subprocess: JSON shapes, errors, streaming."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.conftest import KNOWN_COLLIDING_DEG, Q_C_DEG, TABLE1_DEG, run_cli


@pytest.fixture(scope="module", autouse=True)
def _aspect_ready(aspect):
    """Build the cached aspect once before any CLI subprocess needs it."""


def _json(proc):
    assert proc.stdout.strip(), proc.stderr
    return json.loads(proc.stdout)


def test_ik_of_centre_gives_q_c():
    out = _json(run_cli("kin", "ik", "--pose", "135", "54.7", "0", "--mode", "3", "--json"))
    assert out["ok"] is True
    [sol] = out["solutions"]
    assert sol["mode"] == 3
    assert np.allclose(sol["q"], Q_C_DEG, atol=0.05)
    assert sol["eta"] == pytest.approx(1.0)


def test_ik_all_modes_and_fk_round_trip():
    out = _json(run_cli("kin", "ik", "--pose", "160", "70", "-20", "--json"))
    assert {s["mode"] for s in out["solutions"]} == set(range(1, 9))
    m3 = next(s for s in out["solutions"] if s["mode"] == 3)
    fk = _json(run_cli("kin", "fk", "--q", *map(str, m3["q"]), "--theta2c", str(m3["theta2c"]), "--json"))
    assert np.allclose(fk["pose"], [160, 70, -20], atol=1e-4)
    fk2 = _json(run_cli("kin", "fk", "--q", *map(str, m3["q"]), "--mode", "3", "--json"))
    assert fk2["mode"] == 3


def test_jacobian_at_home():
    out = _json(run_cli("kin", "jac", "--q", *map(str, Q_C_DEG), "--json"))
    assert np.allclose(out["J"], np.eye(3), atol=1e-6)
    assert out["eta"] == pytest.approx(1.0)


@pytest.mark.parametrize("q", [*TABLE1_DEG.tolist(), Q_C_DEG.tolist()])
def test_check_accepts_paper_points(q):
    out = _json(run_cli("check", "--q", *map(str, q), "--json"))
    assert out["ok"] and out["valid"] and out["in_aspect"]
    assert out["reasons"] == []
    assert set(out) >= {"ok", "valid", "in_aspect", "reasons", "eta", "clearance_mm", "mode", "pose"}


def test_check_reports_collision():
    out = _json(run_cli("check", "--q", *map(str, KNOWN_COLLIDING_DEG), "--json"))
    assert out["valid"] is False and out["in_aspect"] is False
    assert "self_collision" in out["reasons"]


def test_check_of_huge_angles_is_strict_json():
    """Joint values near the float range are finite, so they are checked (and refused by the
    joint box), and the answer stays strict JSON: no Infinity from rounding them."""
    proc = run_cli("check", "--q", "1e308", "1e308", "0", "--json")
    assert proc.returncode == 0, proc.stderr

    def no_constants(name: str):
        raise AssertionError(f"{name} in the output")

    out = json.loads(proc.stdout, parse_constant=no_constants)
    assert out["q"] == [1e308, 1e308, 0.0] and not out["valid"] and "outside_joint_box" in out["reasons"]


def test_check_stdin_streams_one_result_per_line():
    lines = "\n".join(
        [json.dumps(TABLE1_DEG[0].tolist()), "[1, 2]", "garbage", json.dumps(KNOWN_COLLIDING_DEG.tolist()), ""]
    )
    proc = run_cli("check", "--stdin", stdin=lines)
    assert proc.returncode == 0, proc.stderr
    results = [json.loads(x) for x in proc.stdout.strip().splitlines()]
    assert len(results) == 4
    assert results[0]["valid"] is True
    assert results[1]["ok"] is False and results[1]["error"]["code"] == "INVALID_REQUEST" and results[1]["line"] == 2
    assert results[2]["ok"] is False and "not JSON" in results[2]["error"]["message"]
    assert results[3]["valid"] is False


@pytest.mark.parametrize(
    "args",
    [
        ("kin", "ik", "--pose", "1", "2", "--json"),
        ("kin", "ik", "--pose", "nan", "2", "3", "--json"),
        ("kin", "ik", "--pose", "135", "54.7", "0", "--mode", "9", "--json"),
        ("kin", "fk", "--q", "a", "b", "c", "--json"),
        ("check", "--json"),
        ("check", "--q", "1", "2", "inf", "--json"),
        ("frobnicate", "--json"),
    ],
)
def test_bad_input_gives_structured_error(args):
    proc = run_cli(*args)
    assert proc.returncode == 2
    out = _json(proc)
    assert out["ok"] is False
    assert out["error"]["code"] == "INVALID_REQUEST"
    assert out["error"]["message"]
    assert "Traceback" not in proc.stderr


def test_bad_geometry_file_is_named(tmp_path):
    bad = tmp_path / "g.toml"
    bad.write_text("[meta]\nschema_version = 1\n")
    proc = run_cli("--geometry", str(bad), "kin", "jac", "--q", "0", "0", "0", "--json")
    assert proc.returncode == 2
    out = _json(proc)
    assert out["error"]["code"] == "GEOMETRY_ERROR" and "kinematics" in out["error"]["message"]


def test_human_output_and_errors_on_stderr():
    proc = run_cli("check", "--q", *map(str, Q_C_DEG))
    assert proc.returncode == 0 and "in A3" in proc.stdout
    proc = run_cli("kin", "ik", "--pose", "1")
    assert proc.returncode == 2 and "INVALID_REQUEST" in proc.stderr


def test_aspect_info_reports_grid_volume_and_nonconvexity():
    out = _json(run_cli("aspect", "info", "--samples", "300", "--json"))
    assert out["grid_shape"] == [360, 360, 360]
    assert out["resolution_deg"] == 1.0
    assert out["volume_deg3"] > 1e5
    assert out["build_seconds"] > 0
    assert out["table1_in_aspect"] == [True] * 4
    assert out["boundary_to_home_segments_leaving_share"] > 0


def test_aspect_plot_writes_png_and_html(tmp_path):
    out = _json(run_cli("aspect", "plot", "--out", str(tmp_path / "a3.png"), "--json"))
    png, html = (tmp_path / "a3.png"), (tmp_path / "a3.html")
    assert out["files"] == [str(png), str(html)]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20000
    assert "plotly" in html.read_text()[:200000].lower()


def test_certs_init_makes_a_ca_and_one_certificate_per_principal(tmp_path):
    import stat

    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    out_dir = tmp_path / "pki"
    proc = run_cli("certs", "init", str(out_dir), "--operators", "alice,bob", "--observers", "eve", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    ca = x509.load_pem_x509_certificate((out_dir / "ca.pem").read_bytes())
    names = {p["name"]: p["role"] for p in out["principals"]}
    assert names == {
        "qspm-router": "router",
        "qspm-encoder": "encoder",
        "qspm-motor": "motor",
        "qspm-planner": "planner",
        "qspm-orchestrator": "orchestrator",
        "qspm-recorder": "recorder",
        "operator-alice": "operator",
        "operator-bob": "operator",
        "observer-eve": "observer",
    }
    for p in out["principals"]:
        cert = x509.load_pem_x509_certificate(open(p["certificate"], "rb").read())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == p["name"]
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        assert stat.S_IMODE((out_dir / f"{p['name']}-key.pem").stat().st_mode) == 0o600
    assert stat.S_IMODE((out_dir / "ca-key.pem").stat().st_mode) == 0o600
    router = x509.load_pem_x509_certificate((out_dir / "qspm-router.pem").read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router" in san.get_values_for_type(x509.DNSName)
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    # Nothing is overwritten unless asked; a bad name is a structured error.
    again = run_cli("certs", "init", str(out_dir), "--json")
    assert again.returncode != 0 and json.loads(again.stdout)["error"]["code"] == "EXISTS"
    bad = run_cli("certs", "init", str(tmp_path / "other"), "--operators", "a/b", "--json")
    assert bad.returncode != 0 and json.loads(bad.stdout)["error"]["code"] == "INVALID_REQUEST"


@pytest.mark.parametrize("rate", ["-1", "nan", "inf"])
def test_up_refuses_a_reset_rate_that_is_not_one(rate):
    proc = run_cli("up", "--insecure", "--port", "17999", "--reset-rate", rate)
    assert proc.returncode == 2 and "INVALID_REQUEST" in proc.stderr and "--reset-rate" in proc.stderr
