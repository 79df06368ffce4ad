"""Fuzzed inputs, property-based (issue 37, item 4).

Property: every survey.yaml, sensor log, ``--set`` override or config file either loads, or
raises the project's own error (:class:`storage.errors.ReefMapError`) whose message names the
file (or the key) and the field; never any other exception. What loads is usable: finite
numbers, strictly increasing stamps, a config that dumps.

The readers are called directly (``read_survey``, ``load_config``): no Prefect run. One small
valid survey is made once per module (tests/survey_factory.py); each example overwrites only the
file it mutates and puts the original back. Deterministic (``derandomize=True``, no example
database); the ``slow`` variants run ten times the examples (``pytest -m slow``).

The failures the fuzzing found, each kept as a plain regression test at the end of this file with
the input that showed it (``test_regression_*``).
"""
from __future__ import annotations

import copy
import io
import math
import os
import re
import string
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import HealthCheck, Phase, event, given, settings
from hypothesis import strategies as st

from flows.config import ReefMapConfig, apply_overrides, dump_config, load_config
from storage.config_base import Section
from storage.errors import ConfigError, SurveyError
from storage.survey import SENSOR_COLUMNS, read_survey
from survey_factory import SURVEY_YAML, make_survey

SLOW_FACTOR = 10
_COMMON = dict(deadline=None, derandomize=True, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                      HealthCheck.filter_too_much, HealthCheck.data_too_large,
                                      HealthCheck.large_base_example])

if os.environ.get("REEFMAP_FUZZ_NO_SHRINK"):   # hunting: report the failures as found (shrinking a survey is slow)
    _COMMON["phases"] = (Phase.explicit, Phase.reuse, Phase.generate)


def fuzz(strategies: dict, examples: int):
    """The property ``fn`` as two tests: ``examples`` cases in the default suite, SLOW_FACTOR x
    as many under ``@pytest.mark.slow``."""
    def deco(fn):
        fast = settings(max_examples=examples, **_COMMON)(given(**strategies)(fn))
        slow = pytest.mark.slow(settings(max_examples=examples * SLOW_FACTOR, **_COMMON)(given(**strategies)(fn)))
        return fast, slow
    return deco


# -- the survey folder, made once ------------------------------------------------------------
@pytest.fixture(scope="module")
def survey(tmp_path_factory) -> Path:
    root = make_survey(tmp_path_factory.mktemp("fuzz") / "survey", frames=2, seconds=0.3)
    read_survey(root)   # the unmutated folder loads
    return root


@contextmanager
def replaced(root: Path, rel: str, content: str | bytes | None):
    """``root/rel`` holds ``content`` (text, bytes; None: removed) inside the block, its original after.
    A sensor's other format (.csv / .parquet) is removed meanwhile, so that the mutated file is read."""
    path = root / rel
    others = [path.with_suffix(s) for s in (".csv", ".parquet") if path.parent.name == "sensors"]
    saved = {p: p.read_bytes() for p in {path, *others} if p.is_file()}
    for p in saved:
        p.unlink()
    try:
        if isinstance(content, str):
            path.write_text(content, encoding="utf-8", errors="surrogatepass")
        elif isinstance(content, bytes):
            path.write_bytes(content)
        yield path
    finally:
        for p in {path, *others}:
            if p.is_file():
                p.unlink()
        for p, b in saved.items():
            p.write_bytes(b)


def _finite_meta(obj, where="survey.yaml") -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite_meta(v, f"{where}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _finite_meta(v, f"{where}[{i}]")
    elif isinstance(obj, float):
        assert math.isfinite(obj), f"{where} loaded as {obj}"


def _check_loaded(s) -> None:
    """What read_survey returns is usable: finite numbers, strictly increasing stamps, one column each."""
    _finite_meta(s.meta.model_dump())
    for stream, df in s.sensors.items():
        required, optional = SENSOR_COLUMNS[stream]
        assert isinstance(df.index, pd.RangeIndex), f"{stream}: rows shifted onto an index {df.index[:3]}"
        assert len(set(df.columns)) == len(df.columns), f"{stream}: duplicate columns {list(df.columns)}"
        for c in df.columns:   # a duplicated column the reader reads (pandas renames the second c.1)
            m = re.fullmatch(r"(.+)\.\d+", c)
            assert not (m and m.group(1) in (*required, *optional)), f"{stream}: column {c} is pandas' rename of a duplicate"
        for c in (*required, *optional):
            if c not in df.columns:
                continue
            assert df[c].dtype.kind in "biuf", f"{stream}.{c} loaded as {df[c].dtype}"
            v = df[c].to_numpy(np.float64)
            ok = np.isfinite(v) | (np.isnan(v) if c == "valid" else False)
            assert ok.all(), f"{stream}.{c} loaded non-finite values {v[~ok][:3]}"
        st_ = df["stamp_s"].to_numpy(np.float64)
        assert (np.diff(st_) > 0).all(), f"{stream}: stamps not strictly increasing"


def _ingest(root: Path, s) -> None:
    """The ingest stage's body (flows/nodes/ingest.py, called without Prefect) on a survey that loaded."""
    import tempfile

    from flows.config import IngestSection
    from flows.nodes.ingest import ingest
    from storage.survey import read_ingested

    with tempfile.TemporaryDirectory() as out:
        figures = ingest(Path(out), IngestSection(), root)
        assert figures["frames"] > 0
        back = read_ingested(Path(out) / "survey.json")
        assert back.meta == s.meta, "survey.json does not read back as survey.yaml's record"


def check_survey(root: Path, file_name: str, fields: tuple[str, ...] = (), ingest: bool = False):
    """read_survey(root) loads (usable) or raises SurveyError with a problem naming ``file_name``
    and, when ``fields`` are given, one of them. Any other exception fails the example. With
    ``ingest``, what loads also goes through the ingest stage's body and survey.json reads back."""
    try:
        s = read_survey(root)
    except SurveyError as e:
        event("SurveyError")
        mine = [p for p in e.problems if file_name in p]
        assert mine, f"no problem names {file_name}: {e.problems}"
        if fields:
            assert any(f in p for p in mine for f in fields), f"no problem names {fields}: {mine}"
        assert all(len(p) < 20_000 for p in e.problems), "a problem message runs past 20,000 characters"
        return None
    event("loads")
    _check_loaded(s)
    if ingest:
        _ingest(root, s)
    return s


# -- value strategies ------------------------------------------------------------------------
YAML_SPECIAL = ["null", "~", "Null", "NULL", "", "yes", "no", "on", "off", "y", "n", "true", "False", ".nan", ".NaN",
                ".inf", "-.inf", "+.inf", "nan", "inf", "0x1F", "0o17", "0b101", "1_000", "1e3", "1e999", "-0",
                "0.", ".5", "+1", "2020-01-01", "2020-01-01T00:00:00Z", "12:30:00", "1:30", "!!binary AAAA", "!!str 1",
                "!!int x", "!!float x", "!!python/object:os.system", "!!set {a}", "!!omap [a: 1]", "&a 1", "*a",
                "&a [*a]", "[", "]", "{", "}", "[1, 2", "{a: 1", "- a", "a: b", ": ", "? a", "#", "# x", "|", ">",
                "|-\n  x", "@", "`", "'", '"', "'a", '"\\x00"', '"\\ud800"', "%YAML 1.2", "---", "...", "--- a",
                "a\tb", "\t", " ", "\n", "\x00", "\x85", "\u2028", "\ufeff", "é", "∞", "9" * 400, "-" + "9" * 60, "a" * 300,
                "2020-13-45", "2020-02-30", "!!timestamp x", "!!bool x", "!!int 0b2", "!!float 1:x"]
NUMBER_LITERALS = ["9" * 5000, "-" + "9" * 4400, "0x" + "f" * 4000, "1e999", "-1e400", "1e-400", ".nan", ".inf",
                   "-.inf", "99999999999999999999999999", "1" + "0" * 309, "0", "-1", "1.5", "0x7fffffffffffffff",
                   "18446744073709551616"]

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(min_value=-(10 ** 40), max_value=10 ** 40),
    st.sampled_from([10 ** 300, -(10 ** 300), 2 ** 63, 2 ** 64, -(2 ** 63) - 1]),
    st.floats(), st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, 0.0, -0.0]),
    st.text(max_size=12), st.sampled_from(YAML_SPECIAL),
)
keys = st.one_of(st.text(max_size=10), st.sampled_from(["name", "camera", "model", "x", "id", "size_m", "bag"]),
                 st.integers(-3, 3), st.none(), st.booleans())
def _nest(children):
    return st.lists(children, max_size=4) | st.dictionaries(keys, children, max_size=4)


values = st.recursive(scalars, _nest, max_leaves=8)


def _paths(d, prefix=()):
    """Every key path of a nested mapping (inner and leaf)."""
    out = []
    for k, v in d.items():
        out.append(prefix + (k,))
        if isinstance(v, dict):
            out.extend(_paths(v, prefix + (k,)))
    return out


SURVEY_PATHS = _paths({**SURVEY_YAML, "ros": {"bag": "sensors/x.bag", "topics": {"imu": "/imu"}}})


def _get(d, path):
    for k in path:
        d = d[k]
    return d


@st.composite
def yaml_mutation(draw):
    """survey.yaml's dict with one to three edits: a key deleted, a value replaced (any type: NaN,
    inf, huge, text, nesting), a value wrapped in a list or moved under another key, an unknown key
    added, or the whole document replaced by a non-mapping. -> (dict or other, top-level keys touched)"""
    doc = copy.deepcopy(SURVEY_YAML)
    touched = []
    for _ in range(draw(st.integers(1, 3))):
        if not isinstance(doc, dict):
            break
        op = draw(st.sampled_from(["delete", "replace", "replace", "wrap", "move", "add", "root"]))
        paths = [p for p in _paths(doc)] + [p for p in SURVEY_PATHS if p[0] == "ros"]
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            if not isinstance(parent.get(k), dict):
                parent[k] = {}
            parent = parent[k]
        if op == "root":
            doc = draw(st.one_of(st.lists(values, max_size=3), scalars))
            touched = []
            break
        touched.append(str(path[0]))
        if op == "delete":
            parent.pop(path[-1], None)
        elif op == "replace":
            parent[path[-1]] = draw(values)
        elif op == "wrap":
            parent[path[-1]] = [parent.get(path[-1])]
        elif op == "move":
            moved = parent.pop(path[-1], None)
            dest = draw(st.sampled_from([p for p in _paths(doc) if isinstance(_get(doc, p), dict)] or [()]))
            target = _get(doc, dest) if dest else doc
            target[path[-1]] = moved
            touched.append(str(dest[0] if dest else path[-1]))
        elif op == "add":
            k = draw(keys)
            parent[k] = draw(values)
            touched.append(str(path[0] if len(path) > 1 else k))
    return doc, tuple(touched)


SURVEY_TEXT = yaml.safe_dump(SURVEY_YAML, sort_keys=False)
TEMPLATE_TEXT = (Path(__file__).resolve().parents[1] / "configs" / "survey-template.yaml").read_text()


@st.composite
def yaml_text(draw):
    """survey.yaml as text or bytes: random, or the valid file (or the template) cut, spliced,
    re-indented, re-encoded, with a number made huge, deeply nested or self-referencing."""
    kind = draw(st.sampled_from(["random", "bytes", "splice", "cut", "number", "nest", "alias", "encode", "lines"]))
    base = draw(st.sampled_from([SURVEY_TEXT, TEMPLATE_TEXT]))
    if kind == "random":
        return draw(st.text(max_size=200))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "splice":
        i = draw(st.integers(0, len(base)))
        return base[:i] + draw(st.one_of(st.text(max_size=20), st.sampled_from(YAML_SPECIAL))) + base[i:]
    if kind == "cut":
        i, j = sorted(draw(st.lists(st.integers(0, len(base)), min_size=2, max_size=2)))
        return base[:i] + base[j:]
    if kind == "number":
        nums = list(re.finditer(r"(?<=[\s\[,:])-?\d+(\.\d+)?(?=[\s,\]}])", base))
        m = draw(st.sampled_from(nums))
        return base[:m.start()] + draw(st.sampled_from(NUMBER_LITERALS)) + base[m.end():]
    if kind == "nest":
        n = draw(st.sampled_from([10, 100, 400, 600]))   # past ~500: RecursionError
        a, b = draw(st.sampled_from([("[", "]"), ("{a: ", "}"), ("- ", "")]))
        if a == "- ":
            return base + "deep:\n" + "".join("  " * i + "-\n" for i in range(n)) + "  " * n + "1\n"
        return base + "deep: " + a * n + "1" + b * n + "\n"
    if kind == "alias":
        return draw(st.sampled_from([
            "x: &a {b: *a}\n", "name: &a [*a]\n", base + "camera2: &c {model: *c}\n",
            "camera: &a {model: *a}\nname: x\n", base.replace("landmark:", "landmark: &l\n  l: *l\nlandmark_:"),
            "&a [*a]\n", "a: &x [&y [*x, *y]]\n"]))
    if kind == "encode":
        enc = draw(st.sampled_from(["utf-16", "utf-32", "latin-1", "cp1252", "utf-8-sig"]))
        return (base + "# é ∞\n").encode(enc, errors="replace")
    lines = base.splitlines(keepends=True)
    op = draw(st.sampled_from(["tab", "dup", "swap", "indent", "crlf"]))
    i = draw(st.integers(0, len(lines) - 1))
    j = draw(st.integers(0, len(lines) - 1))
    if op == "tab":
        lines[i] = "\t" + lines[i]
    elif op == "dup":
        lines.insert(j, lines[i])
    elif op == "swap":
        lines[i], lines[j] = lines[j], lines[i]
    elif op == "indent":
        lines[i] = "   " + lines[i]
    else:
        lines = [l.replace("\n", "\r\n") for l in lines]
    return "".join(lines)


# -- survey.yaml ------------------------------------------------------------------------------
def _json_round_trip(s) -> None:
    """What loaded from survey.yaml survives survey.json (the ingest artifact's record): JSON and back."""
    import json

    from storage.survey import IngestedSurvey

    if s is not None:
        rec = IngestedSurvey(s.meta, s.root)
        back = IngestedSurvey.from_json(json.loads(json.dumps(rec.to_json(), allow_nan=False)))
        assert back.meta == s.meta


def _survey_yaml_structure(survey, mutation):
    doc, touched = mutation
    with replaced(survey, "survey.yaml", yaml.safe_dump(doc, sort_keys=False)):
        _json_round_trip(check_survey(survey, "survey.yaml", touched))


test_survey_yaml_structure, test_survey_yaml_structure_slow = fuzz({"mutation": yaml_mutation()}, 250)(
    _survey_yaml_structure)


def _survey_yaml_text(survey, text):
    with replaced(survey, "survey.yaml", text):
        _json_round_trip(check_survey(survey, "survey.yaml"))


test_survey_yaml_text, test_survey_yaml_text_slow = fuzz({"text": yaml_text()}, 220)(_survey_yaml_text)

finite_or_not = st.one_of(st.floats(), st.integers(), st.sampled_from([math.nan, math.inf, -math.inf, 0, -1, 1e300]))


@st.composite
def camera(draw):
    """The camera block with up to four fields changed: any model name, sizes and focal lengths of
    any sign, type and magnitude, distortion of any length (NaN, inf, strings), a key dropped or added."""
    cam = dict(SURVEY_YAML["camera"])
    field_values = {
        "model": st.one_of(st.sampled_from(["opencv", "fisheye", "pinhole", "OpenCV", "", "radtan"]), scalars),
        "width": st.one_of(st.integers(-5, 200_000), st.sampled_from([0, 2 ** 63, 10 ** 30, 64.0, 64.5, "64"]),
                           finite_or_not, scalars),
        "fx": st.one_of(st.floats(-1e3, 1e3), st.floats(0.1, 1e4), finite_or_not, scalars),
        "cx": st.one_of(st.floats(-1e3, 1e3), finite_or_not, scalars),
        "distortion": st.one_of(st.lists(st.floats(-1, 1), min_size=4, max_size=5),
                                st.lists(st.one_of(st.floats(-1, 1), finite_or_not), max_size=9),
                                st.lists(scalars, max_size=6), scalars),
    }
    field_values.update(height=field_values["width"], fy=field_values["fx"], cy=field_values["cx"])
    for k in draw(st.sets(st.sampled_from(sorted(field_values)), max_size=4)):
        cam[k] = draw(field_values[k])
    for k in draw(st.lists(st.sampled_from(sorted(cam)), max_size=1)):
        cam.pop(k, None)
    if draw(st.integers(0, 4)) == 0:
        cam[draw(keys)] = draw(values)
    return cam


def _camera(survey, cam):
    doc = {**SURVEY_YAML, "camera": cam}
    with replaced(survey, "survey.yaml", yaml.safe_dump(doc, sort_keys=False)):
        s = check_survey(survey, "survey.yaml", ("camera",))
    _json_round_trip(s)
    if s is not None:
        c = s.meta.camera
        assert c.width > 0 and c.height > 0 and c.fx > 0 and c.fy > 0
        assert len(c.distortion) in {"opencv": (4, 5, 8), "fisheye": (4,), "pinhole": (0, 4, 5)}[c.model]


test_camera_calibration, test_camera_calibration_slow = fuzz({"cam": camera()}, 200)(_camera)


@st.composite
def landmark(draw):
    """The tag block with fields changed: family (known, misspelt, any type), id and size_m of any sign,
    type and magnitude; keys dropped or added; the block a list or a scalar."""
    lm = dict(SURVEY_YAML["landmark"])
    field_values = {
        "family": st.one_of(st.sampled_from(["tag36h11", "tag25h9", "tag16h5", "tag36h10", "tag36H11", "aruco", ""]),
                            scalars),
        "id": st.one_of(st.integers(-3, 600), st.sampled_from([2 ** 63, 10 ** 30, 100_001, 1.0, 1.5, "3"]), scalars),
        "size_m": st.one_of(st.floats(-1, 10), finite_or_not, scalars),
    }
    for k in draw(st.sets(st.sampled_from(sorted(field_values)), min_size=1)):
        lm[k] = draw(field_values[k])
    for k in draw(st.lists(st.sampled_from(sorted(lm)), max_size=1)):
        lm.pop(k, None)
    if draw(st.integers(0, 4)) == 0:
        lm[draw(keys)] = draw(values)
    return draw(st.one_of(st.just(lm), st.just(lm), st.just(lm), st.lists(st.just(lm), max_size=1), scalars))


def _landmark(survey, lm):
    with replaced(survey, "survey.yaml", yaml.safe_dump({**SURVEY_YAML, "landmark": lm}, sort_keys=False)):
        s = check_survey(survey, "survey.yaml", ("landmark",))
    _json_round_trip(s)
    if s is not None:
        assert s.meta.landmark.id >= 0 and 0 < s.meta.landmark.size_m <= 5.0


test_landmark_block, test_landmark_block_slow = fuzz({"lm": landmark()}, 150)(_landmark)


# -- sensor logs -------------------------------------------------------------------------------
CELL_SPECIAL = ["", " ", "nan", "NaN", "NA", "N/A", "null", "None", "#N/A", "inf", "-inf", "Infinity", "+inf", "1e400",
                "-1e400", "1e-400", "9" * 30, "9" * 400, "-" + "9" * 25, "-0", "0x1F", "1_000", "1,5", '"', '"1"',
                "'1'", "abc", "∞", "½", "١٢", "1e", "--1", "+1", ".", "1.2.3", "\t1", " 1 ", "1 2", "#", "\\N", "true",
                "\x00", "é", "1d", "1j", "1+2j", "\r", "\n", ";", "TRUE"]
cell = st.one_of(st.sampled_from(CELL_SPECIAL), st.floats().map(repr), st.integers().map(str),
                 st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=8))
header_name = st.one_of(st.sampled_from(["stamp_s", "stamp_s ", " stamp_s", "STAMP_S", "gyro_x", "vel_x", "valid",
                                         "depth_m", "pressure_pa", "altitude_m", "stamp_s.1", "", "Unnamed: 0"]),
                        st.text(alphabet=string.ascii_letters + "_ .\t", max_size=10))


def _table(survey, stream: str) -> tuple[list[str], list[list[str]]]:
    lines = (survey / "sensors" / f"{stream}.csv").read_text().splitlines()
    return lines[0].split(","), [l.split(",") for l in lines[1:]]


def _csv(header, rows, eol="\n") -> str:
    return eol.join([",".join(header), *(",".join(r) for r in rows)]) + eol


@st.composite
def sensor_cells(draw, survey):
    """A sensor CSV with one to four cells replaced: NaN, inf, huge, text, empty, quotes, commas, NUL."""
    stream = draw(st.sampled_from(list(SENSOR_COLUMNS)))
    header, rows = _table(survey, stream)
    for _ in range(draw(st.integers(1, 4))):
        i, j = draw(st.integers(0, len(rows) - 1)), draw(st.integers(0, len(header) - 1))
        rows[i][j] = draw(cell)
    return stream, _csv(header, rows)


@st.composite
def sensor_stamps(draw, survey):
    """Stamps out of order: rows swapped, duplicated, reversed, a stamp repeated, NaN, inf or huge."""
    stream = draw(st.sampled_from(list(SENSOR_COLUMNS)))
    header, rows = _table(survey, stream)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["swap", "dup", "reverse", "repeat", "stamp", "shuffle"]))
        i, j = draw(st.integers(0, len(rows) - 1)), draw(st.integers(0, len(rows) - 1))
        if op == "swap":
            rows[i], rows[j] = rows[j], rows[i]
        elif op == "dup":
            rows.insert(j, list(rows[i]))
        elif op == "reverse":
            rows.reverse()
        elif op == "repeat":
            rows[i][0] = rows[j][0]
        elif op == "stamp":
            rows[i][0] = draw(st.sampled_from(["inf", "-inf", "nan", "1e400", "1e300", "-1e300", "9" * 40, "0", "-0"]))
        else:
            rows = draw(st.permutations(rows))
    return stream, _csv(header, rows)


@st.composite
def sensor_structure(draw, survey):
    """The table's shape: columns dropped, renamed, duplicated, reordered or added; header only;
    empty or blank file; rows with fields more or fewer than the header; CRLF, BOM, binary."""
    stream = draw(st.sampled_from(list(SENSOR_COLUMNS)))
    header, rows = _table(survey, stream)
    eol, prefix, suffix = "\n", "", ""
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "rename", "dupcol", "order", "addcol", "headeronly", "empty",
                                   "morefields", "fewerfields", "crlf", "bom", "garbage", "spaces", "header_again",
                                   "no_header"]))
        j = draw(st.integers(0, len(header) - 1)) if header else 0
        if op == "drop" and len(header) > 1:
            del header[j]
            rows = [r[:j] + r[j + 1:] for r in rows]
        elif op == "rename" and header:
            header[j] = draw(header_name)
        elif op == "dupcol" and header:
            header.append(draw(st.sampled_from([header[j], header[j] + " ", " " + header[j] + "  "])))
            rows = [r + [r[j] if j < len(r) else "1"] for r in rows]
        elif op == "order":
            perm = draw(st.permutations(range(len(header))))
            header = [header[k] for k in perm]
            rows = [[r[k] for k in perm] if len(r) == len(perm) else r for r in rows]
        elif op == "addcol":
            header.append(draw(header_name))
            rows = [r + [draw(st.sampled_from(["1", "x", "", "nan"]))] for r in rows]
        elif op == "headeronly":
            rows = []
        elif op == "empty":
            return stream, draw(st.sampled_from(["", "\n", "\n\n\n", " ", ",", ",,,\n", "\ufeff"]))
        elif op == "morefields" and rows:
            which = draw(st.sampled_from(["all", "some"]))
            rows = [r + ["7"] if which == "all" or k % 3 == 0 else r for k, r in enumerate(rows)]
        elif op == "fewerfields" and rows:
            k = draw(st.integers(0, len(rows) - 1))
            rows[k] = rows[k][:draw(st.integers(0, max(0, len(rows[k]) - 1)))]
        elif op == "crlf":
            eol = draw(st.sampled_from(["\r\n", "\r"]))
        elif op == "bom":
            prefix = "\ufeff"
        elif op == "garbage":
            suffix = draw(st.text(max_size=30))
        elif op == "spaces" and header:
            header = [f"  {h} " for h in header]
        elif op == "header_again" and rows:
            rows.insert(draw(st.integers(0, len(rows))), list(header))
        elif op == "no_header" and rows:
            header = rows.pop(0)
    return stream, prefix + _csv(header, rows, eol) + suffix


def _sensor_csv(survey, data, mutation):
    stream, text = data.draw(mutation(survey))
    with replaced(survey, f"sensors/{stream}.csv", text):
        check_survey(survey, f"{stream}.csv", ingest=True)


def _cells(survey, data):
    _sensor_csv(survey, data, sensor_cells)


def _stamps(survey, data):
    _sensor_csv(survey, data, sensor_stamps)


def _structure(survey, data):
    _sensor_csv(survey, data, sensor_structure)


test_sensor_cells, test_sensor_cells_slow = fuzz({"data": st.data()}, 220)(_cells)
test_sensor_stamps, test_sensor_stamps_slow = fuzz({"data": st.data()}, 150)(_stamps)
test_sensor_structure, test_sensor_structure_slow = fuzz({"data": st.data()}, 250)(_structure)


PARQUET_COLUMN = ["keep", "keep", "keep", "drop", "str", "object", "nan", "inf", "huge", "int", "bool", "datetime",
                  "timedelta", "list", "bytes", "category", "nullable", "rename", "none"]


def _parquet_column(s: pd.Series, how: str, draw):
    n = len(s)
    i = draw(st.integers(0, n - 1))
    if how == "str":
        return s.astype(str)
    if how == "object":
        return pd.Series([draw(st.one_of(st.floats(), st.integers(-10, 10), st.text(max_size=3), st.none()))
                          if k == i else float(v) for k, v in enumerate(s)], dtype=object)
    if how in ("nan", "inf", "huge"):
        v = s.astype(np.float64).copy()
        v.iloc[i] = {"nan": np.nan, "inf": draw(st.sampled_from([np.inf, -np.inf])), "huge": 1e308}[how]
        return v
    if how == "int":
        return (s * 1000).round().astype(np.int64)
    if how == "bool":
        return s > s.median()
    if how == "datetime":
        return pd.to_datetime(s, unit="s")
    if how == "timedelta":
        return pd.to_timedelta(s, unit="s")
    if how == "list":
        return pd.Series([[float(v)] for v in s])
    if how == "bytes":
        return pd.Series([repr(v).encode() for v in s])
    if how == "category":
        return s.astype(str).astype("category")
    if how == "nullable":
        v = s.astype("Float64").copy()
        v.iloc[i] = pd.NA
        return v
    if how == "none":
        return pd.Series([None] * n)
    return s


@st.composite
def sensor_parquet(draw, survey):
    """A sensor Parquet file: each column kept, dropped, renamed or given another type (text, object,
    NaN, inf, ints, bools, datetimes, durations, lists, bytes, categories, nullable NA); no rows; or the
    file's bytes cut or flipped."""
    stream = draw(st.sampled_from(list(SENSOR_COLUMNS)))
    df = pd.read_csv(survey / "sensors" / f"{stream}.csv")
    out = {}
    for c in df.columns:
        how = draw(st.sampled_from(PARQUET_COLUMN))
        if how == "drop":
            continue
        out[draw(header_name) if how == "rename" else c] = _parquet_column(df[c], how, draw)
    table = pd.DataFrame(out)
    if draw(st.integers(0, 9)) == 0:
        table = table.iloc[:0]
    buf = io.BytesIO()
    try:
        table.to_parquet(buf)
    except Exception:   # pyarrow cannot write that mix: not an input anyone can have
        buf = io.BytesIO()
        df.to_parquet(buf)
    raw = bytearray(buf.getvalue())
    damage = draw(st.sampled_from(["none", "none", "none", "cut", "flip"]))
    if damage == "cut":
        raw = raw[:draw(st.integers(0, len(raw) - 1))]
    elif damage == "flip":
        for _ in range(draw(st.integers(1, 8))):
            k = draw(st.integers(0, len(raw) - 1))
            raw[k] = draw(st.integers(0, 255))
    return stream, bytes(raw)


def _parquet(survey, data):
    stream, raw = data.draw(sensor_parquet(survey))
    with replaced(survey, f"sensors/{stream}.parquet", raw):
        check_survey(survey, f"{stream}.parquet", ingest=True)


test_sensor_parquet, test_sensor_parquet_slow = fuzz({"data": st.data()}, 100)(_parquet)


# -- --set overrides and config files -------------------------------------------------------------
def _config_paths(model: type, prefix=()) -> list[tuple[str, ...]]:
    out = []
    for name, f in model.model_fields.items():
        out.append(prefix + (name,))
        if isinstance(f.annotation, type) and issubclass(f.annotation, Section):
            out.extend(_config_paths(f.annotation, prefix + (name,)))
    return out


CONFIG_PATHS = _config_paths(ReefMapConfig)
DEFAULTS = ReefMapConfig().model_dump(mode="json")
CONFIG_LEAVES = [p for p in CONFIG_PATHS if not isinstance(_get(DEFAULTS, p), dict)]


def _like(default):
    """Values of the default's type (ints near it, floats of any size, the other bool)."""
    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(min(default, 0) - 2, max(default, 0) * 2 + 2)
    if isinstance(default, float):
        return st.one_of(st.floats(0, max(2 * abs(default), 1.0)), st.floats())
    if isinstance(default, list):
        return st.lists(st.floats(0, 1), min_size=len(default), max_size=len(default)) if default and \
            isinstance(default[0], float) else st.just(default)
    return st.just(default)
ident = st.text(alphabet=string.ascii_lowercase + "_", min_size=1, max_size=10)
key_part = st.one_of(ident, st.text(max_size=6), st.sampled_from(["", " ", "run", "splat", "track", "0", "-", "=",
                                                                  "..", "é", "x y", "\t"]))


@st.composite
def override(draw):
    """One --set item: a real key path (or a prefix, or one made longer, or with a part misspelt) or a
    random one; '=' and a value: random text, a YAML-special string, a random value dumped as YAML."""
    kind = draw(st.sampled_from(["valid", "valid", "real", "real", "prefix", "longer", "misspelt", "random",
                                 "no_equals"]))
    path = list(draw(st.sampled_from(CONFIG_PATHS)))
    if kind == "valid":   # a leaf set to its default or a value of the default's type
        path = list(draw(st.sampled_from(CONFIG_LEAVES)))
        default = _get(DEFAULTS, path)
        value = draw(st.one_of(st.just(default), _like(default)))
        return f"{'.'.join(path)}={yaml.safe_dump(value, default_flow_style=True).removesuffix(chr(10) + '...' + chr(10)).strip()}"
    if kind == "prefix":
        path = path[:draw(st.integers(0, len(path)))]
    elif kind == "longer":
        path += draw(st.lists(key_part, min_size=1, max_size=2))
    elif kind == "misspelt":
        path[draw(st.integers(0, len(path) - 1))] = draw(key_part)
    elif kind == "random":
        path = draw(st.lists(key_part, max_size=4))
    sep = draw(st.sampled_from([".", ".", ".", "..", " . "]))
    key = sep.join(path)
    if draw(st.integers(0, 9)) == 0:
        key = draw(st.sampled_from(["", " ", "  "])) + key + draw(st.sampled_from(["", " "]))
    if kind == "no_equals":
        return key
    value = draw(st.one_of(
        st.text(max_size=20), st.sampled_from(YAML_SPECIAL), st.sampled_from(NUMBER_LITERALS),
        values.map(lambda v: yaml.safe_dump(v, default_flow_style=True).removesuffix("\n...\n").strip()),
        st.sampled_from(["[" * 600, "{a: " * 600, "[" * 600 + "]" * 600, "&a [*a]", "=", "a=b", "x" * 10000]),
    ))
    return f"{key}={value}"


def _check_config(cfg) -> None:
    assert isinstance(cfg, ReefMapConfig)
    text = dump_config(cfg)   # the run writes it (config.yaml)
    assert ReefMapConfig.model_validate(yaml.safe_load(text)).model_dump(mode="json") == \
        cfg.model_dump(mode="json") or _has_nan(cfg.model_dump(mode="json")), "config does not survive its dump"


def _has_nan(obj) -> bool:
    if isinstance(obj, dict):
        return any(_has_nan(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_has_nan(v) for v in obj)
    return isinstance(obj, float) and math.isnan(obj)


def _overrides(items):
    try:
        cfg = load_config(None, items)
    except ConfigError as e:
        event("ConfigError")
        msg = str(e)
        assert any(i in msg or repr(i) in msg for i in items), f"no --set item named: {msg}"
        if msg.startswith("invalid configuration"):   # one line per bad key, "  - section.key: got ..."
            sections = {k[0] for i in items if (k := [p.strip() for p in i.split("=", 1)[0].split(".") if p.strip()])}
            body = msg.removeprefix(f"invalid configuration in --set {' '.join(items)}:\n")
            assert any(body.startswith(f"  - {sec}") or f"\n  - {sec}" in body for sec in sections), \
                f"no key of the ones set is named: {msg}"
        return
    event("loads")
    _check_config(cfg)


test_set_overrides, test_set_overrides_slow = fuzz({"items": st.lists(override(), min_size=1, max_size=4)}, 300)(
    _overrides)


def _sections(children):
    return st.dictionaries(st.sampled_from([p[0] for p in CONFIG_PATHS] + ["track", "map", "x"]),
                           st.one_of(children, scalars, st.lists(scalars, max_size=2)), max_size=4)


config_docs = st.recursive(
    st.dictionaries(st.sampled_from([p[-1] for p in CONFIG_PATHS] + ["x"]), scalars, max_size=4), _sections,
    max_leaves=10)


def _overrides_on_file(items, data):
    """--set applied over a config file's (possibly odd) mapping: sections that are null, lists, scalars."""
    try:
        merged = apply_overrides(data, items)
    except ConfigError as e:
        event("ConfigError")
        assert any(i.split("=", 1)[0].strip() in str(e) or repr(i) in str(e) for i in items), str(e)
        return
    try:
        cfg = ReefMapConfig.model_validate(merged)
    except Exception as e:   # load_config turns a ValidationError into ConfigError; anything else is a bug
        from pydantic import ValidationError
        assert isinstance(e, ValidationError), f"{type(e).__name__}: {e}"
        event("ValidationError")
        return
    event("loads")
    _check_config(cfg)


test_set_over_config_data, test_set_over_config_data_slow = fuzz(
    {"items": st.lists(override(), min_size=1, max_size=3), "data": config_docs}, 200)(_overrides_on_file)


def _config_file(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz-config.yaml"
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    try:
        cfg = load_config(path)
    except ConfigError as e:
        event("ConfigError")
        assert str(path) in str(e), str(e)
        return
    event("loads")
    _check_config(cfg)


config_text = st.one_of(
    st.text(max_size=100), st.binary(max_size=100), yaml_text(),
    config_docs.map(lambda d: yaml.safe_dump(d, sort_keys=False)),
    st.sampled_from(["run: " + "[" * 600, "run: &a [*a]", "run: {max_workers: " + "9" * 5000 + "}",
                     "run:\n  max_workers: 4\n".encode("utf-16"), "tables: 1\n", "run: null\n", "- run\n"]),
)
test_config_file, test_config_file_slow = fuzz({"text": config_text}, 100)(_config_file)


# -- regressions: the failures the fuzzing found, each with the input that showed it ------------------
SURVEY_REGRESSIONS = [
    # survey.yaml not UTF-8: UnicodeDecodeError
    pytest.param("survey.yaml", (SURVEY_TEXT + "# é\n").encode("latin-1"), ["survey.yaml", "UTF-8"], id="yaml-not-utf8"),
    pytest.param("survey.yaml", "\ufeff".encode("utf-16") + SURVEY_TEXT.encode("utf-16")[2:], ["survey.yaml", "UTF-8"],
                 id="yaml-utf16"),
    # deeply nested YAML: RecursionError
    pytest.param("survey.yaml", SURVEY_TEXT + "deep: " + "[" * 600 + "]" * 600 + "\n", ["survey.yaml", "nested"],
                 id="yaml-deep-flow"),
    pytest.param("survey.yaml", SURVEY_TEXT + "deep: " + "{a: " * 1000 + "1" + "}" * 1000 + "\n",
                 ["survey.yaml", "nested"], id="yaml-deep-mapping"),
    # a self-referencing alias: RecursionError in the key-line index
    pytest.param("survey.yaml", "x: &a {b: *a}\n", ["survey.yaml", "key x", "unknown key"], id="yaml-recursive-alias"),
    # an integer of more than 4300 digits: ValueError from PyYAML
    pytest.param("survey.yaml", SURVEY_TEXT.replace("width: 64", "width: " + "9" * 5000), ["survey.yaml", "digits"],
                 id="yaml-int-5000-digits"),
    # values PyYAML's constructors refuse with a plain exception: ValueError, KeyError, AttributeError
    pytest.param("survey.yaml", SURVEY_TEXT.replace("name: unit-test", "name: 2020-13-45"),
                 ["survey.yaml:1", "'2020-13-45'", "timestamp", "quote it"], id="yaml-bad-date"),
    pytest.param("survey.yaml", SURVEY_TEXT.replace("id: 0", "id: !!bool x"), ["survey.yaml:", "'x'", "!!bool"],
                 id="yaml-bad-bool-tag"),
    pytest.param("survey.yaml", SURVEY_TEXT.replace("name: unit-test", "name: !!timestamp x"),
                 ["survey.yaml:1", "!!timestamp"], id="yaml-bad-timestamp-tag"),
    # ros.bag a name longer than the file system takes: OSError (ENAMETOOLONG) from Path.exists
    pytest.param("survey.yaml", SURVEY_TEXT + "ros: {bag: " + "a" * 300 + ", topics: {imu: /imu}}\n",
                 ["survey.yaml ros.bag", "File name too long"], id="yaml-ros-bag-name-too-long"),
    # an images.csv file name longer than the file system takes: OSError (ENAMETOOLONG) from Path.is_file
    pytest.param("images/images.csv", "stamp_s,file\n1.0," + "a" * 300 + ".png\n", ["images.csv:2", "not found"],
                 id="images-csv-name-too-long"),
    # a hex integer of 4000 digits: loaded as width (no upper bound), and where refused, repr() of it in
    # the message raised ValueError (past sys.get_int_max_str_digits())
    pytest.param("survey.yaml", SURVEY_TEXT.replace("width: 64", "width: 0x" + "f" * 4000),
                 ["survey.yaml:4", "camera.width", "less than or equal to 100000", "16000 bits"], id="yaml-hex-int-4000"),
    pytest.param("survey.yaml", SURVEY_TEXT.replace("cx: 32.0", "cx: 0x" + "f" * 4000),
                 ["survey.yaml:8", "camera.cx", "16000 bits"], id="yaml-hex-int-4000-float-field"),
    # NaN / inf calibration loaded
    pytest.param("survey.yaml", SURVEY_TEXT.replace("cx: 32.0", "cx: .nan"), ["survey.yaml:", "camera.cx", "finite"],
                 id="yaml-cx-nan"),
    pytest.param("survey.yaml", SURVEY_TEXT.replace("imu: 0.01", "imu: .inf"),
                 ["survey.yaml:", "clock_offsets_s.imu", "finite"], id="yaml-clock-offset-inf"),
    pytest.param("survey.yaml", SURVEY_TEXT.replace("- 0.1\n", "- .nan\n", 1),
                 ["survey.yaml:", "extrinsics.camera.translation", "finite"], id="yaml-translation-nan"),
    # a header name that repeats once stripped: TypeError from pd.to_numeric
    pytest.param("sensors/imu.csv", "stamp_s ,gyro_x,gyro_y,gyro_z,acc_x,acc_y,acc_z,stamp_s\n0,0,0,0,0,0,9.8,0\n",
                 ["imu.csv", "column stamp_s", "2 times"], id="csv-dup-column-stripped"),
    # an exact duplicate header name: pandas renamed it stamp_s.1 and the table loaded
    pytest.param("sensors/imu.csv", "stamp_s,gyro_x,gyro_y,gyro_z,acc_x,acc_y,acc_z,stamp_s\n0,0,0,0,0,0,9.8,5\n",
                 ["imu.csv", "column stamp_s", "2 times"], id="csv-dup-column"),
    # inf loaded as a reading, and two inf stamps passed the order check
    pytest.param("sensors/imu.csv", "stamp_s,gyro_x,gyro_y,gyro_z,acc_x,acc_y,acc_z\n0,1e400,0,0,0,0,9.8\n1,0,0,0,0,0,9.8\n",
                 ["imu.csv", "column gyro_x", "infinite", "line(s) 2"], id="csv-inf-reading"),
    pytest.param("sensors/pressure.csv", "stamp_s,depth_m\n0,5\ninf,5\ninf,5\n",
                 ["pressure.csv", "column stamp_s", "infinite", "line(s) 3, 4"], id="csv-inf-stamps"),
    # a cell of 400 digits: pandas keeps a Python int, pd.to_numeric raised OverflowError
    pytest.param("sensors/dvl.csv", "stamp_s,vel_x,vel_y,vel_z,valid\n0,0,0,0,1\n1," + "9" * 400 + ",0,0,1\n",
                 ["dvl.csv", "column vel_x", "infinite", "line(s) 3"], id="csv-int-400-digits"),
    # every row one field longer than the header: pandas took the first column as the index, the
    # columns shifted by one and the table loaded
    pytest.param("sensors/pressure.csv", "stamp_s,depth_m\n0,1,5\n1,2,5\n2,3,5\n",
                 ["pressure.csv", "more fields than the header"], id="csv-rows-longer-than-header"),
    pytest.param("sensors/pressure.csv", "stamp_s,depth_m\n0.5,1,5\n1.5,2\n2.5,3\n",
                 ["pressure.csv", "more fields than the header"], id="csv-first-row-longer-than-header"),
]


@pytest.mark.parametrize("rel, content, words", SURVEY_REGRESSIONS)
def test_regression_survey_inputs(survey, rel, content, words):
    with replaced(survey, rel, content):
        with pytest.raises(SurveyError) as e:
            read_survey(survey)
    mine = [p for p in e.value.problems if Path(rel).name in p]
    assert mine, e.value.problems
    for w in words:
        assert any(w in p for p in mine), (w, mine)


def test_regression_trailing_delimiters_load_unshifted(survey):
    """Every row ending in a comma (a common export): pandas took the first column for row names and
    shifted the others (stamp_s read from depth_m, depth_m reported empty); with index_col=False they stay."""
    with replaced(survey, "sensors/pressure.csv", "stamp_s,depth_m\n0.0,5.5,\n0.5,5.6,\n1.0,5.7,\n"):
        s = read_survey(survey)
    assert s.sensors["pressure"]["stamp_s"].tolist() == [0.0, 0.5, 1.0]
    assert s.sensors["pressure"]["depth_m"].tolist() == [5.5, 5.6, 5.7]


@pytest.mark.parametrize("how", ["datetime", "timedelta"])   # datetime / duration stamps loaded as integers
def test_regression_parquet_time_stamps(survey, how):
    df = pd.read_csv(survey / "sensors" / "imu.csv")
    df["stamp_s"] = pd.to_datetime(df["stamp_s"], unit="s") if how == "datetime" else \
        pd.to_timedelta(df["stamp_s"], unit="s")
    buf = io.BytesIO()
    df.to_parquet(buf)
    with replaced(survey, "sensors/imu.parquet", buf.getvalue()):
        with pytest.raises(SurveyError) as e:
            read_survey(survey)
    assert any("imu.parquet" in p and "column stamp_s" in p and "seconds" in p for p in e.value.problems), \
        e.value.problems


@pytest.mark.parametrize("item, words", [
    # deeply nested value: RecursionError from PyYAML (now: taken as the string typed)
    pytest.param("run.max_workers=" + "[" * 600, ["run.max_workers", "valid integer"], id="deep"),
    # values PyYAML's constructors refuse with a plain exception: ValueError, KeyError
    pytest.param("run.max_workers=2020-13-45", ["run.max_workers", "'2020-13-45'"], id="bad-date"),
    pytest.param("run.max_workers=!!bool x", ["run.max_workers", "'!!bool x'"], id="bad-bool-tag"),
    # an integer of more than 4300 digits: ValueError from PyYAML
    pytest.param("run.max_workers=" + "9" * 5000, ["run.max_workers"], id="int-5000-digits"),
    # an int past 64 bits loaded (torch_threads has no upper bound), then dump_config raised ValueError
    pytest.param("monodepth.torch_threads=0x" + "f" * 4000, ["monodepth.torch_threads", "16000 bits", "past 64 bits"],
                 id="hex-int-4000"),
])
def test_regression_set_values(item, words):
    with pytest.raises(ConfigError) as e:
        load_config(None, [item])
    for w in words:
        assert w in str(e.value)


@pytest.mark.parametrize("content, words", [
    pytest.param("run:\n  max_workers: 4\n".encode("utf-16"), ["UTF-8"], id="not-utf8"),  # UnicodeDecodeError
    pytest.param("run: " + "[" * 600 + "\n", ["nested"], id="deep"),                      # RecursionError
    pytest.param("run:\n  max_workers: " + "9" * 5000 + "\n", ["line 2", "digits"], id="int-5000-digits"),  # ValueError
    pytest.param("run:\n  max_workers: 0x" + "f" * 4000 + "\n", ["run.max_workers", "16000 bits"],
                 id="hex-int-4000"),   # ValueError from repr() in format_validation_error
])
def test_regression_config_file(tmp_path, content, words):
    p = tmp_path / "c.yaml"
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert str(p) in str(e.value)
    for w in words:
        assert w in str(e.value), str(e.value)


@pytest.mark.parametrize("value", ["2020-13-45", "!!bool x", "[" * 600, "9" * 5000, "{a: [1, 2"])
def test_a_simulator_set_value_pyyaml_refuses_is_a_simulation_error(value):
    """`reefmap simulate --set k=v`: a value PyYAML cannot load (a plain ValueError / KeyError /
    RecursionError inside PyYAML) is the simulator's own error naming the key, not a traceback."""
    from stages.simulate.config import load_preset
    from storage.errors import SimulationError

    with pytest.raises(SimulationError, match=r"cannot parse value .* of camera\.width"):
        load_preset("demo", {"camera.width": value})
