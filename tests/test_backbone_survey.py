"""Survey folder contract: every problem at once, with file and line (requirement 7)."""
from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from conftest import ROOT
from storage.errors import SurveyError
from storage.survey import read_survey
from survey_factory import make_survey


def test_good_survey_reads(tmp_path):
    s = read_survey(make_survey(tmp_path / "s", frames=5))
    assert len(s.frames) == 5 and s.meta.camera.model == "opencv"
    assert list(s.sensors) == ["imu", "dvl", "pressure"]
    assert s.frames[0].stamp_s == pytest.approx(1.0)


def test_all_problems_listed_with_file_and_line(tmp_path):
    root = make_survey(tmp_path / "s")
    (root / "sensors" / "pressure.csv").unlink()                              # missing file
    dvl = (root / "sensors" / "dvl.csv").read_text().replace("vel_y", "vely")  # bad column
    (root / "sensors" / "dvl.csv").write_text(dvl)
    imu = (root / "sensors" / "imu.csv").read_text().splitlines()
    imu[10], imu[11] = imu[11], imu[10]                                       # non-monotonic at line 12
    imu[20] = imu[20].replace(imu[20].split(",")[3], "abc", 1)                # not a number, line 21
    (root / "sensors" / "imu.csv").write_text("\n".join(imu) + "\n")
    meta = yaml.safe_load((root / "survey.yaml").read_text())
    meta["camera"]["fx"] = -5
    meta["landmark"]["famly"] = "x"
    (root / "survey.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    (root / "images" / "notastamp.png").write_bytes(b"")
    with pytest.raises(SurveyError) as e:
        read_survey(root)
    msg = str(e.value)
    probs = e.value.problems
    assert any("pressure.csv: missing" in p for p in probs)
    assert any("dvl.csv" in p and "vel_y" in p for p in probs)
    assert any("imu.csv" in p and "gyro_z" in p and "line(s) 21" in p for p in probs)
    assert any("survey.yaml:" in p and "camera.fx" in p for p in probs)
    assert any("landmark.famly" in p and "unknown key" in p for p in probs)
    assert any("notastamp.png" in p for p in probs)
    assert len(probs) >= 6, msg


def test_non_monotonic_stamps_named_with_line(tmp_path):
    root = make_survey(tmp_path / "s")
    lines = (root / "sensors" / "pressure.csv").read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    (root / "sensors" / "pressure.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SurveyError) as e:
        read_survey(root)
    assert "pressure.csv: stamp_s is not strictly increasing at line(s) 7" in str(e.value)


def test_cli_rejects_bad_survey_and_writes_nothing(tmp_path):
    root = make_survey(tmp_path / "s")
    (root / "sensors" / "imu.csv").unlink()
    (root / "survey.yaml").write_text("name: x\n")
    wd = tmp_path / "work"
    r = subprocess.run([sys.executable, "-m", "flows.present.cli", "run", "--survey", str(root), "--workdir", str(wd)],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert "imu.csv: missing" in r.stderr and "key camera: Field required" in r.stderr
    assert not wd.exists()


def test_parquet_sensors_and_images_csv(tmp_path):
    import pandas as pd

    root = make_survey(tmp_path / "s", frames=3)
    df = pd.read_csv(root / "sensors" / "imu.csv")
    df.to_parquet(root / "sensors" / "imu.parquet")
    (root / "sensors" / "imu.csv").unlink()
    names = sorted(p.name for p in (root / "images").iterdir())
    for i, n in enumerate(names):
        (root / "images" / n).rename(root / "images" / f"frame{i}.png")
    pd.DataFrame({"stamp_s": [1.0, 1.5, 2.0], "file": [f"frame{i}.png" for i in range(3)]}).to_csv(
        root / "images" / "images.csv", index=False)
    s = read_survey(root)
    assert [f.stamp_s for f in s.frames] == [1.0, 1.5, 2.0]
    assert len(s.sensors["imu"]) == len(df)
