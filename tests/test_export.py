"""export lerobot: the dataset read back with pyarrow and PyAV alone (no lerobot), bad input, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core import formats as F
from rcmact_cli.core import lerobot as L
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.io.synthetic import SyntheticSpec
from rcmact_cli.stages import export, ingest, sync
from tests.conftest import make_raw_dir
from tests.report_helpers import calibrated_dir

CAMS = ("observation.images.left", "observation.images.right")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> Path:
    return calibrated_dir(tmp_path_factory.mktemp("data"), n_episodes=3)


def source_rows(path: Path, first: int) -> dict:
    with h5py.File(path, "r") as f:
        return {"qpos": f[F.S_QPOS][first:], "action": f[F.S_ACTION][first:],
                **{k: f[F.image_key(k.rsplit(".", 1)[1])][first:] for k in CAMS}}


def test_export_round_trip(tmp_path, calibrated):
    out = tmp_path / "ds"
    res = export.run(export.ExportConfig(episodes=calibrated, out=out, repo_id="lab/eye"))
    info = json.loads((out / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 == res.fps
    assert info["total_episodes"] == 3 and info["total_tasks"] == 1
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [5],
                                                     "names": ["x", "y", "z", "theta", "gripper"]}
    assert info["features"]["action"]["names"] == list(F.Q_LABELS)
    assert info["features"][CAMS[0]]["shape"] == [24, 32, 3]
    assert info["features"][CAMS[0]]["info"]["video.codec"] == "h264"

    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    prov = json.loads((out / export.PROVENANCE_FILE).read_text())
    assert info["total_frames"] == len(data["index"]) == res.total_frames
    assert data["index"] == list(range(res.total_frames))
    assert [r["episode_id"] for r in prov["episodes"]] == ["ep000", "ep001", "ep002"]
    assert prov["format"] == export.EXPORT_FORMAT and prov["stage"] == "export"
    assert prov["repo_id"] == "lab/eye" and prov["config"]["task"] == export.DEFAULT_TASK
    files = sorted(calibrated.glob("*.h5"))
    assert [i["sha256"] for i in prov["inputs"]] == [F.sha256_file(p) for p in files]

    videos = {k: L.read_video(out / f"videos/{k}/chunk-000/file-000.mp4") for k in CAMS}
    for rec, ep in zip(prov["episodes"], eps):
        with h5py.File(calibrated / rec["file"], "r") as f:
            assert rec["first_row"] == f.attrs[F.A_TASK_START] > 0  # fiducial touches left out
        src = source_rows(calibrated / rec["file"], rec["first_row"])
        n = len(src["qpos"])
        assert ep["length"] == rec["frames"] == n and ep["tasks"] == [export.DEFAULT_TASK]
        rows = slice(ep["dataset_from_index"], ep["dataset_to_index"])
        np.testing.assert_array_equal(np.array(data["observation.state"][rows]),
                                      src["qpos"].astype(np.float32))
        np.testing.assert_array_equal(np.array(data["action"][rows]), src["action"].astype(np.float32))
        assert data["frame_index"][rows] == list(range(n))
        assert set(data["episode_index"][rows]) == {ep["episode_index"]}
        np.testing.assert_allclose(data["timestamp"][rows], np.arange(n) / 30, atol=1e-6)
        for k in CAMS:
            frames, times = videos[k]
            a = round(ep[f"videos/{k}/from_timestamp"] * 30)
            assert round(ep[f"videos/{k}/to_timestamp"] * 30) == a + n
            np.testing.assert_allclose(times[a:a + n], np.arange(a, a + n) / 30, atol=1e-9)
            err = np.abs(frames[a:a + n].astype(int) - src[k])
            assert err.mean() < 4, (k, err.mean())  # H.264 yuv420p of flat synthetic frames
        # stats of this episode, as lerobot lays them out
        np.testing.assert_allclose(ep["stats/observation.state/mean"],
                                   src["qpos"].astype(np.float32).mean(0), rtol=1e-6)
        assert np.array(ep[f"stats/{CAMS[0]}/mean"]).shape == (3, 1, 1)
    assert sum(len(v[0]) for v in videos.values()) == 2 * res.total_frames

    stats = json.loads((out / L.STATS_PATH).read_text())
    assert set(stats) == set(info["features"])
    for k in ("observation.state", "action"):
        x = np.array(data[k])
        np.testing.assert_allclose(stats[k]["mean"], x.mean(0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(stats[k]["std"], x.std(0), rtol=1e-5, atol=1e-9)
        np.testing.assert_array_equal(stats[k]["min"], x.min(0))
        assert stats[k]["count"] == [res.total_frames]
    assert set(stats[CAMS[0]]) == set(L.STAT_NAMES)

    tasks = pq.read_table(out / L.TASKS_PATH)
    assert tasks.column("task_index").to_pylist() == [0]
    assert tasks.column("__index_level_0__").to_pylist() == [export.DEFAULT_TASK]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert 'LeRobotDataset("lab/eye"' in (out / "README.md").read_text()


def test_all_rows_and_file_rollover(tmp_path, calibrated):
    """Tiny size limits put every episode in its own data and video files."""
    out = tmp_path / "ds"
    res = export.run(export.ExportConfig(episodes=calibrated, out=out, all_rows=True,
                                         data_file_mb=1e-6, video_file_mb=1e-6))
    assert [r["first_row"] for r in res.episodes] == [0, 0, 0]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["data/file_index"] for e in eps] == [0, 1, 2]
    for rec, ep in zip(res.episodes, eps):
        data = pq.read_table(out / f"data/chunk-000/file-{ep['data/file_index']:03d}.parquet").to_pydict()
        assert data["index"] == list(range(ep["dataset_from_index"], ep["dataset_to_index"]))
        src = source_rows(calibrated / rec["file"], 0)
        for k in CAMS:
            assert ep[f"videos/{k}/from_timestamp"] == 0.0
            frames, _ = L.read_video(out / f"videos/{k}/chunk-000/file-{ep[f'videos/{k}/file_index']:03d}.mp4")
            assert len(frames) == len(src[k])
            assert np.abs(frames.astype(int) - src[k]).mean() < 4


def test_synced_episodes_export_in_the_robot_frame(tmp_path, calibrated):
    synced = calibrated.parent / "synced"
    res = export.run(export.ExportConfig(episodes=synced, out=tmp_path / "ds"))
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet").to_pydict()
    rec = res.episodes[1]
    src = source_rows(synced / rec["file"], rec["first_row"])
    first = sum(r["frames"] for r in res.episodes[:1])
    np.testing.assert_array_equal(np.array(data["observation.state"][first:first + rec["frames"]]),
                                  src["qpos"].astype(np.float32))
    assert "the robot frame of each episode" in (tmp_path / "ds/README.md").read_text()


def test_reexport_replaces_an_earlier_export_only(tmp_path, calibrated):
    out = tmp_path / "ds"
    export.run(export.ExportConfig(episodes=calibrated, out=out, task="first"))
    export.run(export.ExportConfig(episodes=calibrated, out=out, task="second"))
    assert json.loads((out / export.PROVENANCE_FILE).read_text())["config"]["task"] == "second"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not an rcmact LeRobot export"):
        export.run(export.ExportConfig(episodes=calibrated, out=other))
    assert (other / "keep.txt").read_text() == "x"
    with pytest.raises(InputError, match="holds the input"):
        export.run(export.ExportConfig(episodes=calibrated, out=calibrated))


def test_refuses_fractional_rate_and_odd_frames(tmp_path):
    raw = make_raw_dir(tmp_path, n=1)
    ingest.run(ingest.IngestConfig(inputs=(raw,), out=tmp_path / "ing"))
    sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "idx", rate=12.5))
    with pytest.raises(InputError, match="rate_hz: rate .* is not a whole number"):
        export.run(export.ExportConfig(episodes=tmp_path / "idx", out=tmp_path / "a"))
    sync.run(sync.SyncConfig(episodes=tmp_path / "ing", out=tmp_path / "odd", image_size=(31, 24)))
    with pytest.raises(InputError, match="ep000.h5: observations/images/left: frames are 31x24"):
        export.run(export.ExportConfig(episodes=tmp_path / "odd", out=tmp_path / "b"))
    with pytest.raises(InputError, match="written by .rcmact ingest., expected .rcmact sync. or .rcmact calibrate."):
        export.run(export.ExportConfig(episodes=tmp_path / "ing", out=tmp_path / "c"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("kw, field", [({"repo_id": "noslash"}, "--repo-id"), ({"crf": 60}, "--crf"),
                                       ({"task": " "}, "--task"), ({"gop": 0}, "--gop"),
                                       ({"video_file_mb": 0}, "--video-file-mb")])
def test_config_errors_name_the_option(kw, field):
    with pytest.raises(ConfigError, match=field):
        export.ExportConfig(**kw)


def test_cli_export_lerobot(tmp_path, calibrated):
    runner = CliRunner()
    out = tmp_path / "ds"
    r = runner.invoke(app, ["export", "lerobot", str(calibrated), "--out", str(out),
                            "--repo-id", "lab/eye", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["repo_id"] == "lab/eye" and len(res["episodes"]) == 3 and res["fps"] == 30
    r = runner.invoke(app, ["export", "lerobot", str(calibrated), "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    assert "3 episode(s)" in r.output and "rcmact/t" in r.output
    r = runner.invoke(app, ["export", "lerobot", str(tmp_path / "missing"), "--out", str(out)])
    assert r.exit_code == 2 and "directory not found" in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = runner.invoke(app, ["export", "lerobot", str(calibrated), "--repo-id", "a b"])
    assert r.exit_code == 2 and "--repo-id" in r.output


def test_stats_pool_like_the_whole_and_subsample_large_frames():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(30, 5)), rng.normal(2.0, 3.0, size=(50, 5))
    pooled = L.aggregate_stats([{"x": L.vector_stats(a)}, {"x": L.vector_stats(b)}])["x"]
    both = np.concatenate([a, b])
    np.testing.assert_allclose(pooled["mean"], both.mean(0), rtol=1e-12)
    np.testing.assert_allclose(pooled["std"], both.std(0), rtol=1e-12)  # pooled population variance
    np.testing.assert_array_equal(pooled["min"], both.min(0))
    assert pooled["count"].tolist() == [80]
    np.testing.assert_allclose(L.vector_stats(both)["q50"], np.median(both, 0))
    assert L.stats_frame(np.zeros((480, 640, 3))).shape == (120, 160, 3)  # every 4th pixel, as lerobot
    assert L.stats_frame(np.zeros((96, 128, 3))).shape == (96, 128, 3)
    img = np.zeros((4, 6, 8, 3), np.uint8)
    img[..., 0] = 255
    s = L.image_stats(img)
    assert s["mean"].shape == (3, 1, 1) and s["mean"].ravel().tolist() == [1.0, 0.0, 0.0]
    assert s["count"].tolist() == [4]
    assert len(L.sample_indices(50)) == 50 and len(L.sample_indices(1000)) == 177  # lerobot's counts


def test_export_refuses_an_incomplete_input_folder(tmp_path, calibrated):
    import shutil

    from rcmact_cli.core.errors import InputError

    broken = tmp_path / "cal"
    shutil.copytree(calibrated, broken)
    (broken / "manifest.json").unlink()  # as a killed calibrate leaves it
    with pytest.raises(InputError, match="manifest"):
        export.run(export.ExportConfig(episodes=broken, out=tmp_path / "ds"))
    assert not (tmp_path / "ds").exists()
