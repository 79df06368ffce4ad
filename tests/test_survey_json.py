"""survey.json typed (storage.survey.IngestedSurvey, storage.artifacts.IngestArtifact): what ingest
writes is the HEAD dict byte for byte, it reads back to the same record, and a broken file names
itself, the field and the fix."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stages.geometry import T_from_xyz_quat
from storage import formats
from storage.errors import StoreError
from storage.survey import IngestedSurvey, SurveyMeta, read_ingested
from survey_factory import SURVEY_YAML

# survey.yaml's quaternion Q_RAW, normalised by its reading to Q_UNIT, which dividing by its norm
# again would move (the survey.json reader must not)
Q_RAW = Q_UNIT = None
_rng = np.random.default_rng(0)
while Q_RAW is None:
    q = _rng.normal(size=4)
    q = (q / np.linalg.norm(q) * 1.001).tolist()
    q1 = [float(x) / float(np.linalg.norm(q)) for x in q]
    n2 = float(np.linalg.norm(q1))
    if [x / n2 for x in q1] != q1:
        Q_RAW, Q_UNIT = q, q1


def _record(tmp_path, **meta) -> IngestedSurvey:
    m = SurveyMeta.model_validate({**SURVEY_YAML, **meta})
    return IngestedSurvey(m, tmp_path / "survey", tmp_path / "survey" / "reference" / "trajectory.csv", None,
                          {"reference_trajectory": "sha256:0", "reference_sparse": None, "truth": None})


def _write(tmp_path, obj) -> object:
    p = tmp_path / "ingest" / "survey.json"
    p.parent.mkdir(exist_ok=True)
    formats.write_json(p, obj)
    return p


def test_to_json_is_the_ingest_dict_and_reads_back_to_the_same_bytes(tmp_path):
    rec = _record(tmp_path, extrinsics={"camera": {"translation": [1, 0, 0.5], "rotation_wxyz": Q_RAW}})
    legacy = {**rec.meta.model_dump(mode="json"), "root": str(rec.root),
              "reference_trajectory": str(rec.reference_trajectory), "reference_sparse": None,
              "digests": dict(rec.digests)}
    a = _write(tmp_path, rec.to_json()).read_bytes()
    assert a == json.dumps(legacy, indent=1, sort_keys=True).encode() + b"\n"
    back = read_ingested(tmp_path / "ingest" / "survey.json")
    assert back == rec
    assert list(rec.meta.extrinsics.camera.rotation_wxyz) == Q_UNIT
    assert list(back.meta.extrinsics.camera.rotation_wxyz) == Q_UNIT       # not renormalised
    assert _write(tmp_path, back.to_json()).read_bytes() == a
    # the plain blocks the per-frame stages key on: those of the JSON file
    assert back.meta.camera.model_dump(mode="json") == json.loads(a)["camera"]
    assert back.meta.landmark.model_dump(mode="json") == json.loads(a)["landmark"]


def test_extrinsic_is_the_navigation_nodes_matrix(tmp_path):
    rec = _record(tmp_path, extrinsics={"camera": {"translation": [0.1, -0.3, 0.2], "rotation_wxyz": Q_RAW}})
    d = json.loads(json.dumps(rec.to_json()))
    for sensor in ("camera", "imu", "dvl"):
        e = d["extrinsics"][sensor]
        want = T_from_xyz_quat(np.asarray(e["translation"], float), np.asarray(e["rotation_wxyz"], float))
        assert np.array_equal(rec.extrinsic(sensor), want)
    assert np.array_equal(rec.extrinsic("imu"), np.eye(4))
    assert rec.truth_dir == tmp_path / "survey" / "truth"
    assert rec.clock_offset_s("imu") == 0.01


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["camera"].pop("fx"), "camera.fx"),
    (lambda d: d.pop("root"), "key root"),
    (lambda d: d.update(camra={}), "key camra: unknown key"),
    (lambda d: d["extrinsics"]["camera"].update(rotation_wxyz=[2, 0, 0, 0]), "extrinsics.camera.rotation_wxyz"),
])
def test_a_broken_survey_json_names_file_field_and_fix(tmp_path, edit, field):
    d = _record(tmp_path).to_json()
    edit(d)
    p = _write(tmp_path, d)
    with pytest.raises(StoreError) as e:
        read_ingested(p)
    msg = str(e.value)
    assert str(p) in msg and field in msg, msg
    assert "delete its artifact folder" in msg and str(p.parent) in msg, msg


def test_a_survey_json_that_is_not_json_or_missing(tmp_path):
    p = tmp_path / "ingest" / "survey.json"
    p.parent.mkdir()
    p.write_text('{"name": ')
    with pytest.raises(StoreError, match="not valid JSON.*delete its artifact folder"):
        read_ingested(p)
    p.write_text("[1, 2]")
    with pytest.raises(StoreError, match="not a JSON object"):
        read_ingested(p)
    with pytest.raises(StoreError, match="cannot be read"):
        read_ingested(tmp_path / "nowhere" / "survey.json")


def test_ingest_artifact_handle(tmp_path):
    from flows.config import IngestSection
    from flows.nodes.ingest import ingest
    from flows.runs import new_run
    from storage.artifacts import IngestArtifact
    from survey_factory import make_survey

    root = make_survey(tmp_path / "s")
    m = ingest.run(new_run(tmp_path / "w", "{}", ["ingest"], ["test"]), IngestSection(), survey=root)
    art = IngestArtifact(m)
    assert art.survey.root == root.resolve() and art.survey.name == "unit-test"
    assert art.survey.to_json() == formats.read_json(m.path("survey.json"))
    assert list(art.frames()["name"]) == sorted(p.name for p in (root / "images").iterdir())
    assert art.has_sensor("dvl") and "depth_m" in art.sensor("pressure").columns
