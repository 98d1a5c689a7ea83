"""Ingest, sync and calibrate on good input: contents, provenance, determinism."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import h5py
import numpy as np
import pytest

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core.errors import InputError
from rcmact_cli.io.synthetic import SyntheticSpec, trajectory_c0
from rcmact_cli.stages import calibrate, ingest, sync
from tests.conftest import make_raw_dir


def chain(tmp: Path, raw: Path, reference_episode: Optional[str] = None, **sync_kw):
    ing = ingest.run(ingest.IngestConfig(inputs=(raw,), out=tmp / "ingested"))
    syn = sync.run(sync.SyncConfig(episodes=tmp / "ingested", out=tmp / "synced", **sync_kw))
    cal = calibrate.run(calibrate.CalibrateConfig(episodes=tmp / "synced", out=tmp / "calibrated",
                                                  reference_episode=reference_episode))
    return ing, syn, cal


def test_ingest_copies_streams_and_stamps_provenance(tmp_path, raw_dir):
    res = ingest.run(ingest.IngestConfig(inputs=(raw_dir,), out=tmp_path / "ing"))
    assert [e["episode_id"] for e in res.episodes] == ["ep000", "ep001", "ep002"]
    manifest = json.loads((tmp_path / "ing" / "manifest.json").read_text())
    row = manifest["episodes"][0]
    assert 55 < row["streams"]["proprio"]["rate_hz"] < 65
    assert 28 < row["streams"]["left"]["rate_hz"] < 32
    assert row["sha256"] == F.sha256_file(raw_dir / "ep000.h5")
    with h5py.File(raw_dir / "ep000.h5") as a, h5py.File(tmp_path / "ing" / "ep000.h5") as b:
        assert F.attr_str(b.attrs["format"]) == F.EPISODE_FORMAT
        assert F.attr_str(b.attrs["stage"]) == "ingest"
        inputs = json.loads(b.attrs["inputs"])
        assert inputs == [{"path": str(raw_dir / "ep000.h5"), "sha256": row["sha256"]}]
        np.testing.assert_array_equal(a["proprio/q"][()], b["proprio/q"][()])
        assert bytes(a["camera/left/frames"][3]) == bytes(b["camera/left/frames"][3])
        assert b["camera/left/frames"].attrs["encoding"] == "jpeg"


def test_sources_never_modified(tmp_path, raw_dir):
    before = {p.name: F.sha256_file(p) for p in raw_dir.iterdir()}
    chain(tmp_path, raw_dir)
    assert before == {p.name: F.sha256_file(p) for p in raw_dir.iterdir()}


def test_sync_grid_interpolation_and_actions(tmp_path, raw_dir):
    _, syn, _ = chain(tmp_path, raw_dir)
    with h5py.File(tmp_path / "synced" / "ep000.h5") as f, h5py.File(raw_dir / "ep000.h5") as r:
        t = f["t_ns"][()]
        assert np.all(np.diff(t) > 0)
        steps = np.diff(t) / (1e9 / 30)
        assert np.allclose(steps, np.round(steps), atol=1e-6)  # on the grid (gaps = rejected rows)
        q = f["observations/qpos"][()]
        t0 = r["proprio/t_ns"][0]
        # The synthetic proprio is a smooth known curve: interpolation error stays tiny.
        want = trajectory_c0((t - t0) / 1e9)
        from rcmact_cli.io.synthetic import REFERENCE_FIDUCIALS  # noqa: F401
        theta_err = np.angle(np.exp(1j * (q[:, 3] - want[:, 3])))
        assert np.abs(theta_err).max() < 1e-3
        assert np.all(np.diff(q[:, 3]) > -0.5)  # unwrapped: no 2*pi jumps
        assert set(np.unique(q[:, 4])) <= {0.0, 1.0}  # gripper held, never interpolated
        a = f["action"][()]
        assert a.shape == q.shape
        imgs = f["observations/images/left"]
        assert imgs.shape == (len(t), 24, 32, 3) and imgs.dtype == np.uint8
        assert f.attrs["task_start_index"] > 0
        err = f["sync/left_dt_ns"][()]
        assert np.abs(err).max() <= 25e6  # 0.75 of a 30 Hz step
    rep = syn.episodes[0]
    assert rep["rows"] + sum(rep["rejected_rows"].values()) >= rep["grid_rows"]
    assert rep["time_error_ms"]["left"]["p95"] < 25


def test_sync_action_is_next_state_without_commands(tmp_path):
    raw = make_raw_dir(tmp_path, n=1, spec=SyntheticSpec(with_command=False, drop_prob=0.0))
    chain(tmp_path, raw)
    with h5py.File(tmp_path / "synced" / "ep000.h5") as f:
        q, a = f["observations/qpos"][()], f["action"][()]
        np.testing.assert_allclose(a[:-2, :3], q[1:-1, :3], atol=1e-6)


def test_sync_no_resample_pairs_by_index(tmp_path, raw_dir):
    chain(tmp_path, raw_dir, resample=False)
    with h5py.File(tmp_path / "synced" / "ep000.h5") as f, h5py.File(raw_dir / "ep000.h5") as r:
        assert not f.attrs["resampled"]
        n = len(f["t_ns"])
        np.testing.assert_array_equal(f["t_ns"][()], r["proprio/t_ns"][:n])
        np.testing.assert_array_equal(f["sync/left_frame_index"][()], np.arange(n))
        # Pairing a 60 Hz stream with 30 Hz frames by index drifts: large measured errors.
        assert np.abs(f["sync/left_dt_ns"][()]).max() > 1e9
    rates = {}
    for p in F.list_h5(tmp_path / "calibrated"):
        with F.open_h5(p) as f:
            assert f.attrs[F.A_RATE_HZ] == 60.0  # the nominal grid, the same in every episode
            rates[p.stem] = float(f.attrs[F.A_MEASURED_RATE_HZ])
    assert all(abs(r - 60.0) < 1.5 for r in rates.values()) and len(set(rates.values())) > 1
    report = json.loads((tmp_path / "synced" / "sync_report.json").read_text())
    assert {e["episode_id"]: e["measured_rate_hz"] for e in report["episodes"]} == rates


def test_sync_no_resample_refuses_a_stream_off_its_nominal_rate(tmp_path, raw_dir):
    ingest.run(ingest.IngestConfig(inputs=(raw_dir,), out=tmp_path / "ing"))
    with pytest.raises(InputError, match=r"proprio runs at 59\.\d+ Hz, not near the nominal 30 Hz") as e:
        sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "syn", resample=False,
                                 index_rate=30.0))
    assert "proprio/t_ns" in str(e.value) and "ep000.h5" in str(e.value)


def test_sync_resizes_frames(tmp_path, raw_dir):
    chain(tmp_path, raw_dir, image_size=(16, 12))
    with h5py.File(tmp_path / "calibrated" / "ep001.h5") as f:
        assert f["observations/images/right"].shape[1:] == (12, 16, 3)
        assert list(f.attrs["image_size"]) == [16, 12]
        with h5py.File(raw_dir / "ep001.h5") as raw:  # the camera model follows the frames: 32x24 -> 16x12
            for key in ("K", "P"):
                src, dst = raw["camera/right"].attrs[key], f["observations/images/right"].attrs[key]
                assert np.allclose(dst[:2], src[:2] / 2) and np.allclose(dst[2], src[2])


def test_calibrate_recovers_transform_and_remaps(tmp_path):
    spec = SyntheticSpec(fiducial_noise_mm=0.0, offset_mm=1.5, offset_deg=5.0)
    raw = make_raw_dir(tmp_path, n=3, spec=spec)
    _, _, cal = chain(tmp_path, raw, reference_episode="ep000")
    # C0 = the first episode's robot frame; every episode's remapped trajectory must then
    # coincide with ep000's robot-frame trajectory composed through the true transforms.
    with h5py.File(tmp_path / "calibrated" / "ep002.h5") as f:
        R, d = f["calibration/R"][()], f["calibration/d"][()]
        q, qr = f["observations/qpos"][()], f["robot_frame/qpos"][()]
        np.testing.assert_allclose(q[:, :3], G.apply_inverse(R, d, qr[:, :3]))
        np.testing.assert_array_equal(q[:, 3:], qr[:, 3:])  # theta, gripper unchanged
        assert f.attrs["format"] == F.CALIBRATED_FORMAT
        assert f["observations/images/left"].shape[0] == len(q)
    assert cal.episodes[0]["offset_mm"] < 1e-9
    assert all(e["fre_rms_mm"] < 1e-9 for e in cal.episodes)


def test_calibrate_with_phantom_reference_recovers_truth_within_noise(tmp_path):
    rng = np.random.default_rng(5)
    from rcmact_cli.io.synthetic import REFERENCE_FIDUCIALS, write_synthetic_episode
    raw = tmp_path / "raw"
    raw.mkdir()
    truths = {}
    noise = 0.02
    for i in range(4):
        truths[f"ep{i}"] = write_synthetic_episode(raw / f"ep{i}.h5", rng, f"ep{i}",
                                                   SyntheticSpec(fiducial_noise_mm=noise))
    F.write_phantom(raw / "phantom.json", REFERENCE_FIDUCIALS, {"test": 1})
    _, _, cal = chain(tmp_path, raw)
    assert cal.reference.endswith("phantom.json")
    for e in cal.episodes:
        t = truths[e["episode_id"]]
        # A point 10 mm from the fiducials' centroid: error of the recovered transform there.
        p = np.array([[0.0, 0.0, -5.0]])
        err = np.linalg.norm(G.apply(e["R"], e["d"], p) - G.apply(t["R"], t["d"], p))
        assert err < 6 * noise
        assert e["fre_rms_mm"] < 4 * noise
        assert e["fre_rms_mm"] > 0


@pytest.mark.parametrize("n", [1, 2])
def test_calibrate_reduced_fiducial_counts(tmp_path, raw_dir, n):
    ingest.run(ingest.IngestConfig(inputs=(raw_dir,), out=tmp_path / "i"))
    sync.run(sync.SyncConfig(episodes=tmp_path / "i", out=tmp_path / "s"))
    res = calibrate.run(calibrate.CalibrateConfig(episodes=tmp_path / "s", out=tmp_path / "c",
                                                  fiducials=n))
    assert f"{n} fiducial" in res.note
    for e in res.episodes:
        if n == 1:
            np.testing.assert_allclose(e["R"], np.eye(3))


def test_rerun_gives_identical_files(tmp_path, raw_dir):
    """Same inputs, same place: every output file is byte-identical (no clocks, no randomness)."""
    import shutil

    digests = []
    for k in range(3):
        work = tmp_path / "work"
        if work.exists() and k == 1:  # the third run replaces the second's folders in place
            shutil.rmtree(work)
        chain(work, raw_dir)
        digests.append({str(p.relative_to(work)): F.sha256_file(p)
                        for p in sorted(work.rglob("*")) if p.is_file()})
    # episodes per stage, a manifest per folder, the sync report and calibration summary
    assert len(digests[0]) == 3 * 3 + 3 + 2
    assert digests[0] == digests[1] == digests[2]
    assert not [p for p in tmp_path.rglob(".*")]  # no build folder or temp file left


def test_raw_uint8_and_png_frames(tmp_path):
    for enc in (None, "png"):
        root = tmp_path / str(enc)
        raw = make_raw_dir(root, n=1, spec=SyntheticSpec(encoding=enc))
        chain(root, raw)
        with h5py.File(root / "synced" / "ep000.h5") as f:
            img = f["observations/images/left"][0]
            assert img.std() > 5  # the disc is there: frames decoded, not blank
