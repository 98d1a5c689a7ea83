"""Bad input to ingest/sync/calibrate: one clear line naming file and field, exit 2, no output."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from rcmact_cli.cli import app
from rcmact_cli.io.synthetic import SyntheticSpec
from tests.conftest import make_raw_dir, reseal

runner = CliRunner()


def _replace(f, key, data, **kw):
    attrs = dict(f[key].attrs)
    del f[key]
    ds = f.create_dataset(key, data=data, **kw)
    for k, v in attrs.items():
        ds.attrs[k] = v


CORRUPTIONS = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[:2000]), "not a readable HDF5 file"),
    "not_hdf5": (lambda p: p.write_text("hello"), "not a readable HDF5 file"),
    "missing_proprio": (lambda f: f.__delitem__("proprio/q"), "/proprio/q: missing"),
    "missing_camera": (lambda f: f.__delitem__("camera/right"), "/camera/right/t_ns: missing"),
    "wrong_shape": (lambda f: _replace(f, "proprio/q", f["proprio/q"][:, :4]),
                    "/proprio/q: shape"),
    "wrong_dtype": (lambda f: _replace(f, "proprio/t_ns", f["proprio/t_ns"][()].astype(float)),
                    "/proprio/t_ns: dtype"),
    "nan": (lambda f: f["proprio/q"].__setitem__((5, 1), np.nan), "/proprio/q: NaN or inf at row 5"),
    "inf": (lambda f: f["fiducials/p"].__setitem__((0, 0), np.inf), "/fiducials/p: NaN or inf"),
    "non_monotonic": (lambda f: _swap(f, "camera/left/t_ns", 7), "/camera/left/t_ns: timestamps go backwards"),
    "duplicate": (lambda f: _dup(f, "proprio/t_ns", 9), "/proprio/t_ns: duplicate timestamp at index 10"),
    "no_overlap": (lambda f: _shift(f, "camera/left/t_ns", 10**11), "never overlap"),
    "unit": (lambda f: f.attrs.__setitem__("length_unit", "m"), "length_unit: length unit is 'm'"),
    "bad_frame": (lambda f: f["camera/left/frames"].__setitem__(3, np.zeros(10, np.uint8)),
                  "frame 3 is not a JPEG image"),
    "frame_count": (lambda f: _replace(f, "camera/left/t_ns", f["camera/left/t_ns"][:-3]),
                    "/camera/left/frames:"),
    "format": (lambda f: f.attrs.__setitem__("format", "other"), "format: format is 'other'"),
    "camera_K": (lambda f: f["camera/left"].attrs.__setitem__("K", np.eye(2)), "/camera/left@K: float64 (2, 2)"),
    "camera_P": (lambda f: f["camera/right"].attrs.__setitem__("P", np.full((3, 4), np.nan)),
                 "/camera/right@P: float64 (3, 4), expected finite (3, 4)"),
}


def _swap(f, key, i):
    t = f[key][()]
    t[i], t[i + 1] = t[i + 1], t[i]
    f[key][...] = t


def _dup(f, key, i):
    t = f[key][()]
    t[i + 1] = t[i]
    f[key][...] = t


def _shift(f, key, dt):
    f[key][...] = f[key][()] + dt


def corrupt(path: Path, name: str) -> str:
    fn, msg = CORRUPTIONS[name]
    if name in ("truncated", "not_hdf5"):
        fn(path)
    else:
        with h5py.File(path, "r+") as f:
            fn(f)
    return msg


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_ingest_strict_rejects_with_one_line(tmp_path, raw_dir, name):
    bad = raw_dir / "ep001.h5"
    msg = corrupt(bad, name)
    out = tmp_path / "out"
    r = runner.invoke(app, ["ingest", str(raw_dir), "--out", str(out), "--strict"])
    assert r.exit_code == 2, r.output
    lines = [l for l in r.output.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    assert str(bad) in r.output.replace("\n", "") and msg in r.output.replace("\n", ""), r.output
    assert not out.exists()  # no partial output


def test_ingest_lenient_skips_and_lists(tmp_path, raw_dir):
    corrupt(raw_dir / "ep001.h5", "nan")
    r = runner.invoke(app, ["ingest", str(raw_dir), "--out", str(tmp_path / "o"), "--json"])
    assert r.exit_code == 0, r.output
    import json
    res = json.loads(r.stdout)
    assert [e["episode_id"] for e in res["episodes"]] == ["ep000", "ep002"]
    assert "ep001.h5" in res["rejected"][0]["source"]
    assert sorted(p.name for p in (tmp_path / "o").glob("*.h5")) == ["ep000.h5", "ep002.h5"]


def test_ingest_empty_directory(tmp_path):
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["ingest", str(tmp_path / "empty"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no raw episodes" in r.output


def test_ingest_duplicate_episode_ids(tmp_path, raw_dir):
    shutil.copy(raw_dir / "ep000.h5", raw_dir / "copy.h5")
    r = runner.invoke(app, ["ingest", str(raw_dir), "--out", str(tmp_path / "o"), "--strict"])
    assert r.exit_code == 2 and "already used" in r.output


def test_sync_rejects_raw_not_ingested(tmp_path, raw_dir):
    r = runner.invoke(app, ["sync", str(raw_dir), "--out", str(tmp_path / "s")])
    assert r.exit_code == 2 and "no manifest.json: not a complete output of `rcmact ingest`" in r.output
    assert not (tmp_path / "s").exists()


def test_sync_bad_options(tmp_path, raw_dir):
    r = runner.invoke(app, ["sync", str(raw_dir), "--rate", "-1"])
    assert r.exit_code == 2 and "--rate" in r.output
    r = runner.invoke(app, ["sync", str(raw_dir), "--image-size", "big"])
    assert r.exit_code == 2 and "WxH" in r.output


def _synced(tmp_path, raw_dir):
    assert runner.invoke(app, ["ingest", str(raw_dir), "-o", str(tmp_path / "i")]).exit_code == 0
    assert runner.invoke(app, ["sync", str(tmp_path / "i"), "-o", str(tmp_path / "s")]).exit_code == 0
    return tmp_path / "s"


@pytest.mark.parametrize("case,msg", [
    ("collinear", "collinear"), ("coincident", "apart"),
])
def test_calibrate_refuses_degenerate_fiducials(tmp_path, raw_dir, case, msg):
    s = _synced(tmp_path, raw_dir)
    with h5py.File(s / "ep001.h5", "r+") as f:
        p = f["fiducials/p"][()]
        if case == "collinear":
            p[2] = p[0] + 2.0 * (p[1] - p[0])
        else:
            p[1] = p[0] + 0.01
        f["fiducials/p"][...] = p
    r = runner.invoke(app, ["calibrate", str(s), "--out", str(tmp_path / "c")])
    assert r.exit_code == 2 and "ep001.h5 differs from its SHA-256 in manifest.json" in r.output
    reseal(s)
    r = runner.invoke(app, ["calibrate", str(s), "--out", str(tmp_path / "c")])
    assert r.exit_code == 2, r.output
    out = r.output.replace("\n", "")
    assert "ep001.h5" in out and "/fiducials/p" in out and msg in out


def test_calibrate_bad_fiducial_count_and_reference(tmp_path, raw_dir):
    s = _synced(tmp_path, raw_dir)
    r = runner.invoke(app, ["calibrate", str(s), "--fiducials", "4"])
    assert r.exit_code == 2 and "--fiducials" in r.output
    r = runner.invoke(app, ["calibrate", str(s), "--reference-episode", "nope", "-o", str(tmp_path / "c")])
    assert r.exit_code == 2 and "nope" in r.output
    (tmp_path / "ph.json").write_text("{not json")
    r = runner.invoke(app, ["calibrate", str(s), "--reference", str(tmp_path / "ph.json"),
                            "-o", str(tmp_path / "c")])
    assert r.exit_code == 2 and "ph.json" in r.output


def test_calibrate_in_place_refused(tmp_path, raw_dir):
    s = _synced(tmp_path, raw_dir)
    r = runner.invoke(app, ["calibrate", str(s), "--out", str(s)])
    assert r.exit_code == 2 and "input directory" in r.output
