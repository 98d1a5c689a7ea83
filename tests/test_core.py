"""Core: geometry identities and recoveries, atomic writes, provenance and phantom round trips."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import GeometryError, InputError


@pytest.fixture
def rng():
    return np.random.default_rng(42)


def test_inverse_and_compose_identities(rng):
    R, d = G.random_rotation(rng, 30), rng.normal(size=3)
    Ri, di = G.inverse(R, d)
    Rc, dc = G.compose(Ri, di, R, d)
    np.testing.assert_allclose(Rc, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(dc, 0, atol=1e-12)
    p = rng.normal(size=(7, 3))
    np.testing.assert_allclose(G.apply_inverse(R, d, G.apply(R, d, p)), p, atol=1e-12)


def test_so3_exp_log_round_trip(rng):
    for angle in (1e-9, 0.3, 2.0, np.pi - 1e-7):
        axis = rng.normal(size=3)
        w = axis / np.linalg.norm(axis) * angle
        R = G.so3_exp(w)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert G.rotation_angle_deg(R) == pytest.approx(np.degrees(angle), abs=1e-5)
        np.testing.assert_allclose(G.so3_exp(G.so3_log(R)), R, atol=1e-6)


def test_rotate_xy_is_the_in_plane_part_of_a_rotation_about_z(rng):
    v, angle = rng.normal(size=(4, 3, 2)), rng.uniform(-np.pi, np.pi, size=(4, 1))
    out = G.rotate_xy(v, angle)
    for i in range(4):
        R = G.so3_exp(np.array([0.0, 0.0, angle[i, 0]]))
        np.testing.assert_allclose(out[i], v[i] @ R[:2, :2].T, atol=1e-12)
    np.testing.assert_allclose(G.rotate_xy(out, -angle), v, atol=1e-12)  # Rz(-a) Rz(a) = I
    np.testing.assert_allclose(G.rotate_xy([1.0, 0.0], np.pi / 2), [0.0, 1.0], atol=1e-15)


def test_kabsch_recovers_transform_including_reflection_cases(rng):
    reflections = 0
    for _ in range(50):
        R, d = G.random_rotation(rng, 180), rng.normal(size=3) * 5
        x = rng.normal(size=(3, 3)) * 6
        y = G.apply(R, d, x)
        H = (y - y.mean(0)).T @ (x - x.mean(0))
        U, _, Vt = np.linalg.svd(H)
        reflections += np.linalg.det(U) * np.linalg.det(Vt) < 0
        R2, d2 = G.kabsch(x, y)
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(d2, d, atol=1e-9)
        assert np.linalg.det(R2) == pytest.approx(1.0)
    assert reflections > 0  # the fix was exercised, not just present


def test_noisy_fiducials_recovered_within_noise(rng):
    sigma, errs = 0.02, []
    x = np.array([[-6.0, -4, 3], [6.5, -3, 2.5], [0.5, 7, 3.5]])
    for _ in range(200):
        R, d = G.random_rotation(rng, 5), rng.normal(size=3)
        y = G.apply(R, d, x) + rng.normal(0, sigma, x.shape)
        R2, d2 = G.fit_rigid(x, y)
        target = np.array([0.0, 0.0, 0.0])  # the workspace centre, inside the fiducials
        errs.append(np.linalg.norm(G.apply(R2, d2, target) - G.apply(R, d, target)))
    # TRE at the centroid ~ sigma * sqrt(3 / N): the fit averages the noise down.
    assert np.sqrt(np.mean(np.square(errs))) < sigma * 1.5


def test_one_and_two_point_fits():
    x = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    d = np.array([1.0, 2, 3])
    R1, d1 = G.fit_rigid(x[:1], x[:1] + d)
    np.testing.assert_allclose(R1, np.eye(3))
    np.testing.assert_allclose(d1, d)
    Rz = G.so3_exp([0, 0, 0.2])
    R2, d2 = G.fit_rigid(x, G.apply(Rz, d, x))
    np.testing.assert_allclose(G.apply(R2, d2, x), G.apply(Rz, d, x), atol=1e-12)
    # The rotation about the pair's own axis is unobservable: taken from the prior (none).
    Rx = G.so3_exp([0.3, 0, 0])
    R3, _ = G.fit_rigid(x, G.apply(Rx, d, x))
    np.testing.assert_allclose(R3, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("pts,msg", [
    ([[0, 0, 0], [1, 0, 0], [2, 0, 0.001]], "collinear"),
    ([[0, 0, 0], [0.1, 0, 0], [0, 5, 0]], "apart"),
])
def test_degenerate_configurations_refused(pts, msg):
    with pytest.raises(GeometryError, match=msg):
        G.fit_rigid(np.array(pts, float), np.array(pts, float))


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.h5"
    with pytest.raises(RuntimeError):
        with F.create_h5(target) as f:
            f["x"] = np.arange(3)
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_provenance_round_trip(tmp_path):
    src = tmp_path / "in.bin"
    src.write_bytes(b"abc")
    prov = F.Provenance(format=F.SYNCED_FORMAT, stage="sync", config={"rate": 30.0},
                        inputs=[F.input_record(src)])
    with F.create_h5(tmp_path / "o.h5", prov) as f:
        f["x"] = 1
    with F.open_h5(tmp_path / "o.h5", [F.SYNCED_FORMAT]) as f:
        back = F.read_provenance(f)
    assert back["stage"] == "sync" and back["config"] == {"rate": 30.0}
    assert back["inputs"][0]["sha256"] == \
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"  # SHA-256("abc")
    with pytest.raises(InputError, match="expected 'rcmact-calibrated'"):
        with F.open_h5(tmp_path / "o.h5", [F.CALIBRATED_FORMAT]):
            pass


def test_version_mismatch_refused(tmp_path):
    with h5py.File(tmp_path / "v.h5", "w") as f:
        f.attrs["format"] = F.SYNCED_FORMAT
        f.attrs["format_version"] = 99
    with pytest.raises(InputError, match="format_version 99"):
        with F.open_h5(tmp_path / "v.h5", [F.SYNCED_FORMAT]):
            pass


def test_phantom_round_trip_and_errors(tmp_path):
    fids = {1: np.array([1.0, 2, 3]), 2: np.array([4.0, 5, 6])}
    F.write_phantom(tmp_path / "p.json", fids, {"eye": 24})
    back = F.read_phantom(tmp_path / "p.json")
    np.testing.assert_array_equal(back["fiducials"][2], fids[2])
    assert back["phantom_id"] == F.phantom_id({"eye": 24})
    d = json.loads((tmp_path / "p.json").read_text())
    d["length_unit"] = "m"
    (tmp_path / "q.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="length unit"):
        F.read_phantom(tmp_path / "q.json")


def test_write_json_is_deterministic(tmp_path):
    F.write_json(tmp_path / "a.json", {"b": 1, "a": np.float64(2.5), "c": [np.int64(3)]})
    F.write_json(tmp_path / "b.json", {"c": [3], "a": 2.5, "b": 1})
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()


def test_a_workflow_engines_marker_is_not_a_stale_file(tmp_path):
    from rcmact_cli.core import folders as FD

    (tmp_path / "ep.h5").write_bytes(b"x")
    FD.write_manifest(tmp_path, "sync", {}, [])
    (tmp_path / ".snakemake_timestamp").write_bytes(b"")  # Snakemake's directory-output marker
    FD.verify_folder(tmp_path, ("sync",))
    (tmp_path / "stale.h5").write_bytes(b"y")
    with pytest.raises(InputError, match="stale.h5 is not in manifest.json"):
        FD.verify_folder(tmp_path, ("sync",))
