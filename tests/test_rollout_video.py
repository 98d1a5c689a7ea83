"""report/video.py: one rollout trial as an MP4, a still and a keyframe strip (`rcmact report --video`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.core.errors import InputError
from rcmact_cli.report import video as V
from rcmact_cli.stages import evaluate

runner = CliRunner()


def _frames_in(path: Path) -> tuple[int, int, int]:
    """(left frames, W, H) of a trial file."""
    with h5py.File(path) as f:
        n = len(f["camera/left/frames"])
    im = V.read_trial(path).frames["left"][0]
    return n, im.shape[1], im.shape[0]


def test_project_is_the_camera_matrix():
    K = np.array([[100.0, 0, 16], [0, 100.0, 12], [0, 0, 1]])
    P = K @ np.hstack([np.eye(3), [[0], [0], [50.0]]])  # camera 50 mm above the origin, looking along +z
    np.testing.assert_allclose(V.project(P, np.zeros(3)), [16, 12])
    np.testing.assert_allclose(V.project(P, np.array([5.0, -2.5, 0])), [16 + 10, 12 - 5])


def _synthetic_trial(grasped: np.ndarray) -> V.Trial:
    T = len(grasped)
    t = np.arange(T, dtype=np.int64) * 10**9 // 60
    img = np.zeros((24, 32, 3), np.uint8)
    frames = {c: [img] * (T // 2) for c in ("left", "right")}
    return V.Trial(path=Path("x.h5"), frames=frames, exposure_ns={c: t[::2][:T // 2] for c in frames},
                   P={c: np.eye(3, 4) for c in frames}, t_ns=t, tip=np.zeros((T, 3)), commanded=np.zeros((T, 3)),
                   gripper_cmd=grasped.astype(float), grasped=grasped.astype(bool),
                   ring=np.tile([0.0, 0.0, 5.0], (T, 1)) - np.linspace(-1, 2, T)[:, None] * [1, 0, 0])


def test_keyframes_are_the_grasp_and_the_release():
    g = np.zeros(600, np.int8)
    g[200:400] = 1  # held from step 200, released at 400
    trial = _synthetic_trial(g)
    assert V.events(trial) == [(200, "grasp"), (400, "release")]
    pairs = V._pair(trial)
    keys = V.keyframe_steps(trial, pairs)
    assert [label for _, label in keys] == ["start", "grasp", "transport", "release", "end"]
    assert [pairs[f][2] for f, _ in keys] == [0, 200, 300, 400, 598]
    # no grasp: start, the closest approach (the ring passes the tip a third of the way in),
    # end, and two frames spread between
    trial = _synthetic_trial(np.zeros(600, np.int8))
    assert V.closest_approach(trial) == 200
    keys = V.keyframe_steps(trial, pairs)
    assert sorted(label for _, label in keys) == ["", "", "closest", "end", "start"]
    frames = [f for f, _ in keys]
    assert frames == sorted(frames) and min(np.diff(frames)) >= 50 and (100, "closest") in keys


def test_trial_becomes_video_still_and_keyframes(sim_run, tmp_path):
    trial = sim_run / "rollouts" / "trial_000.h5"
    n, w, h = _frames_in(trial)
    media = V.write_media(trial, tmp_path, scale=3)
    cap = cv2.VideoCapture(str(tmp_path / V.VIDEO_FILE))
    assert cap.isOpened()
    size = (2 * w * 3, h * 3 + V.BAR_PX)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n == media["frames"]
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == size
    read = 0
    while cap.read()[0]:
        read += 1
    assert read == n
    still = cv2.imread(str(tmp_path / V.STILL_FILE))
    assert (still.shape[1], still.shape[0]) == size
    strip = cv2.imread(str(tmp_path / V.KEYFRAMES_FILE))
    assert strip.shape[:2] == (V.LABEL_PX + 2 * h * 2, 5 * w * 2)  # five tiles, left over right, 2x
    assert media["trial"]["sha256"] == V.F.sha256_file(trial) and len(media["keyframes"]) == 5
    V.write_media(trial, tmp_path / "again", scale=3)  # the same trial gives the same bytes
    for name in (V.VIDEO_FILE, V.STILL_FILE, V.KEYFRAMES_FILE):
        assert (tmp_path / "again" / name).read_bytes() == (tmp_path / name).read_bytes()


def test_the_projected_tip_lands_on_the_instrument(sim_run):
    """/truth/tip under P, read at each frame's exposure, falls on the instrument's grey pixels
    (the retina is red) in every frame that shows it; 3 px lower it mostly does not."""
    trial = V.read_trial(sim_run / "rollouts" / "trial_000.h5")
    on, off = [], []
    for i, j, step in V._pair(trial):
        for cam, k in (("left", i), ("right", j)):
            img = trial.frames[cam][k].astype(int)
            x, y = (int(c) for c in V.project(trial.P[cam], trial.tip[step]))
            if 1 <= x < img.shape[1] - 1 and 1 <= y < img.shape[0] - 4:
                for dy, hits in ((0, on), (3, off)):
                    patch = img[y + dy - 1:y + dy + 2, x - 1:x + 2]
                    hits.append(bool((np.abs(patch[..., 0] - patch[..., 2]) < 40).any()))
    assert len(on) > 20
    assert all(on) and np.mean(off) < 0.5


def test_video_bad_inputs(sim_run, tmp_path):
    with pytest.raises(InputError, match="not found"):
        V.choose_trial(tmp_path / "nothing")
    bare = tmp_path / "bare"
    shutil.copytree(sim_run / "rollouts", bare)
    (bare / "manifest.json").unlink()
    with pytest.raises(InputError, match="no manifest.json"):
        V.choose_trial(bare)
    with pytest.raises(InputError, match="expected `rcmact rollout`"):
        V.choose_trial(sim_run / "cal")
    no_truth = tmp_path / "no_truth.h5"
    shutil.copy(sim_run / "rollouts" / "trial_000.h5", no_truth)
    with h5py.File(no_truth, "a") as f:
        del f["truth/tip"]
    with pytest.raises(InputError, match="truth/tip: missing"):
        V.write_media(no_truth, tmp_path / "out")
    no_p = tmp_path / "no_p.h5"
    shutil.copy(sim_run / "rollouts" / "trial_000.h5", no_p)
    with h5py.File(no_p, "a") as f:
        del f["camera/right"].attrs["P"]
    with pytest.raises(InputError, match="camera/right attr P"):
        V.write_media(no_p, tmp_path / "out")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(InputError, match="not a readable HDF5"):
        V.write_media(tmp_path / "junk.h5", tmp_path / "out")
    assert not (tmp_path / "out" / V.VIDEO_FILE).exists()


def test_cli_report_video(sim_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(sim_run / "run", run, ignore=shutil.ignore_patterns("eval"))
    evaluate.run(evaluate.EvaluateConfig(run=run, rollouts=sim_run / "rollouts"))
    out = tmp_path / "report"
    r = runner.invoke(app, ["report", str(run), "--out", str(out), "--video", str(sim_run / "rollouts")])
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    assert report["media"]["trial"]["path"] == str(sim_run / "rollouts" / "trial_000.h5")
    assert report["media"]["trial"] in report["inputs"]
    assert {V.STILL_FILE, V.KEYFRAMES_FILE} <= set(report["figures"]) and (out / V.VIDEO_FILE).is_file()
    r = runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "r2"), "--video", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "--video" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "r2").exists()  # refused before anything was written
