"""Reader and validator of a survey folder (docs/ARCHITECTURE.md "Survey folder").

:func:`read_survey` checks the whole folder and raises one :class:`SurveyError` that
lists every problem at once (file, line, field, fix) — like a compiler, not like a
first-failure assert. It returns a :class:`Survey` with typed calibration and the
sensor tables as pandas DataFrames, stamps as float64 seconds in the sensor's own
clock (``clock_offsets_s`` is added later, by the stages that fuse streams).

:class:`IngestedSurvey` is the ingest artifact's ``survey.json`` typed (docs/ARCHITECTURE.md
"Stage graph", ingest): what every later stage reads of the survey. :func:`read_ingested`
reads it back and names the file, the field and the fix when it is broken.
"""
from __future__ import annotations

import logging
import os
import re
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from storage.config_base import YamlProblem, load_yaml, safe_repr
from storage.errors import StoreError, SurveyError

logger = logging.getLogger(__name__)

# Examples of RAW extensions, for messages and tests only: no gate. Which files are frames is
# decided by their bytes (probe_image): whatever LibRaw opens, or what an OpenCV reader takes.
RAW_EXTENSIONS = {".dng", ".nef", ".cr2", ".cr3", ".arw", ".orf", ".rw2", ".raf", ".pef", ".srw", ".raw", ".3fr", ".iiq", ".erf", ".mos", ".kdc"}

# stream -> (required columns, optional columns); units in docs/ARCHITECTURE.md "Survey folder"
SENSOR_COLUMNS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "imu": (("stamp_s", "gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z"), ()),
    "dvl": (("stamp_s", "vel_x", "vel_y", "vel_z", "valid"), ("altitude_m",)),
    "pressure": (("stamp_s",), ("depth_m", "pressure_pa")),
}
REFERENCE_COLUMNS = ("stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz")


# -- survey.yaml schema ---------------------------------------------------------
_NORMALISED = "survey_json"   # validation context: the values come from survey.json, already normalised


class _Strict(BaseModel):
    # NaN / inf are no calibration, offset or size: "Input should be a finite number"
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CameraCalibration(_Strict):
    model: Literal["opencv", "fisheye", "pinhole"]
    width: int = Field(gt=0, le=100_000)    # [px] of the developed RAW frame
    height: int = Field(gt=0, le=100_000)   # [px]
    fx: float = Field(gt=0)     # [px]
    fy: float = Field(gt=0)     # [px]
    cx: float                   # [px]
    cy: float                   # [px]
    distortion: tuple[float, ...] = ()

    @model_validator(mode="after")
    def _check_distortion(self):
        n = len(self.distortion)
        allowed = {"opencv": (4, 5, 8), "fisheye": (4,), "pinhole": (0, 4, 5)}[self.model]
        if n not in allowed:
            raise ValueError(f"model {self.model} takes {allowed} distortion coefficients, got {n}")
        if self.model == "pinhole" and any(abs(d) > 0 for d in self.distortion):
            raise ValueError("model pinhole must have zero distortion; use opencv or fisheye")
        return self

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


class Extrinsic(_Strict):
    """T_body_<sensor>: translation [m], rotation quaternion w x y z."""
    translation: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]

    @field_validator("rotation_wxyz")
    @classmethod
    def _unit(cls, q, info: ValidationInfo):
        n = float(np.linalg.norm(q))
        if not 0.99 < n < 1.01:
            raise ValueError(f"quaternion must have unit norm, got norm {n:.4f}")
        if (info.context or {}).get(_NORMALISED):
            # survey.json holds the quaternion survey.yaml's reading normalised: dividing by its
            # norm again would move the last bits of about one in three quaternions
            return tuple(float(x) for x in q)
        return tuple(float(x) / n for x in q)

    def T(self) -> np.ndarray:
        """[4, 4] T_body_<sensor> (the numerics of stages.geometry.T_from_xyz_quat)."""
        from scipy.spatial.transform import Rotation

        q = np.asarray(self.rotation_wxyz, np.float64)
        T = np.zeros((4, 4))
        T[:3, :3] = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
        T[:3, 3] = np.asarray(self.translation, np.float64)
        T[3, 3] = 1.0
        return T


class Extrinsics(_Strict):
    camera: Extrinsic
    imu: Extrinsic = Extrinsic(translation=(0, 0, 0), rotation_wxyz=(1, 0, 0, 0))
    dvl: Extrinsic = Extrinsic(translation=(0, 0, 0), rotation_wxyz=(1, 0, 0, 0))


class ClockOffsets(_Strict):
    """Seconds added to each stream's stamps to bring it onto the common clock."""
    camera: float = 0.0
    imu: float = 0.0
    dvl: float = 0.0
    pressure: float = 0.0


class Landmark(_Strict):
    family: Literal["tag36h11", "tag25h9", "tag16h5", "tag36h10"] = "tag36h11"
    id: int = Field(0, ge=0, le=100_000)
    size_m: float = Field(0.30, gt=0, le=5.0)   # black square's edge [m]


class Water(_Strict):
    density_kg_m3: float = Field(1025.0, ge=990.0, le=1050.0)
    surface_pressure_pa: float = Field(101325.0, gt=0)


class TagPosition(_Strict):
    """Where the tag is on Earth (optional; only the products' UTM copies read it)."""
    latitude_deg: float = Field(ge=-90.0, le=90.0)      # [deg] WGS 84 latitude of the tag centre
    longitude_deg: float = Field(ge=-180.0, le=180.0)   # [deg] WGS 84 longitude
    heading_deg: float | None = Field(None, ge=-360.0, le=360.0)  # [deg] azimuth of the tag frame's +x axis, clockwise from true north; null = 90 (+x east)


class RosSource(_Strict):
    bag: str
    topics: dict[Literal["imu", "dvl", "pressure"], str]


class SurveyMeta(_Strict):
    name: str
    camera: CameraCalibration
    extrinsics: Extrinsics
    clock_offsets_s: ClockOffsets = ClockOffsets()
    landmark: Landmark = Landmark()
    water: Water = Water()
    ros: RosSource | None = None
    tag: TagPosition | None = None


@dataclass
class Frame:
    stamp_s: float     # sensor clock [s]
    path: Path


@dataclass
class Survey:
    root: Path
    meta: SurveyMeta
    frames: list[Frame]
    sensors: dict[str, "object"]          # stream -> pandas DataFrame
    sensor_files: dict[str, Path]
    reference_trajectory: Path | None = None
    reference_sparse: Path | None = None
    warnings: list[str] = field(default_factory=list)


# -- survey.json: the ingest artifact's record of the survey ---------------------------
class _SurveyJson(SurveyMeta):
    """survey.json's schema: survey.yaml's fields and what ingest adds (for validation only)."""
    root: str
    reference_trajectory: str | None = None
    reference_sparse: str | None = None
    digests: dict[str, str | None] = {}


@dataclass(frozen=True)
class IngestedSurvey:
    """survey.json of the ingest artifact, typed: survey.yaml as validated, the survey folder
    (absolute), its reference/ paths and the content digests of reference/ and truth/ that key
    the stages reading them through these paths (flows/nodes/ingest.py)."""
    meta: SurveyMeta
    root: Path
    reference_trajectory: Path | None = None
    reference_sparse: Path | None = None
    digests: dict[str, str | None] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.meta.name

    @property
    def truth_dir(self) -> Path:
        """``<root>/truth`` (docs/ARCHITECTURE.md "Survey folder"); it may not exist."""
        return self.root / "truth"

    def extrinsic(self, sensor: Literal["camera", "imu", "dvl"]) -> np.ndarray:
        """[4, 4] T_body_<sensor> of survey.yaml ``extrinsics`` (identity where survey.yaml has none)."""
        return getattr(self.meta.extrinsics, sensor).T()

    def clock_offset_s(self, stream: Literal["camera", "imu", "dvl", "pressure"]) -> float:
        """[s] survey.yaml ``clock_offsets_s.<stream>``."""
        return float(getattr(self.meta.clock_offsets_s, stream))

    def to_json(self) -> dict:
        """The survey.json object (storage.formats.write_json writes it)."""
        return {
            **self.meta.model_dump(mode="json"),
            "root": str(self.root),
            "reference_trajectory": str(self.reference_trajectory) if self.reference_trajectory else None,
            "reference_sparse": str(self.reference_sparse) if self.reference_sparse else None,
            "digests": dict(self.digests),
        }

    @classmethod
    def from_json(cls, d: Any, source: str | Path = "survey.json") -> "IngestedSurvey":
        """The record of a survey.json object; StoreError naming ``source``, each bad field and the fix."""
        fix = (f"survey.json is written by the ingest stage: delete its artifact folder "
               f"{Path(source).parent} and run again to re-ingest the survey")
        if not isinstance(d, dict):
            raise StoreError(f"{source}: not a JSON object of survey fields (got {type(d).__name__}); {fix}")
        try:
            j = _SurveyJson.model_validate(d, context={_NORMALISED: True})
        except ValidationError as e:
            problems = []
            for err in e.errors():
                key = ".".join(str(p) for p in err["loc"])
                msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
                got = "" if err["type"] == "missing" else f" (got {_shown(err.get('input'))})"
                problems.append(f"key {key}: {msg}{got}")
            raise StoreError(f"{source}: {len(problems)} bad field(s): {'; '.join(problems)}; {fix}") from None
        meta = SurveyMeta.model_validate({k: getattr(j, k) for k in SurveyMeta.model_fields})
        return cls(meta, Path(j.root), Path(j.reference_trajectory) if j.reference_trajectory else None,
                   Path(j.reference_sparse) if j.reference_sparse else None, dict(j.digests))


def read_ingested(path: str | Path) -> IngestedSurvey:
    """survey.json of an ingest artifact (:class:`IngestedSurvey`); StoreError naming the file,
    the field and the fix when it is missing, not JSON or not a survey record."""
    import json

    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise StoreError(f"{path}: cannot be read ({e.strerror or e}); survey.json is written by the ingest "
                         f"stage: delete its artifact folder {path.parent} and run again") from e
    except ValueError as e:
        raise StoreError(f"{path}: not valid JSON ({e}); survey.json is written by the ingest stage: delete "
                         f"its artifact folder {path.parent} and run again to re-ingest the survey") from e
    return IngestedSurvey.from_json(d, path)


# -- reading --------------------------------------------------------------------
def read_survey(root: str | Path) -> Survey:
    """Validate the survey folder at ``root``; raise SurveyError listing all problems."""
    root = Path(root)
    problems: list[str] = []
    if not root.is_dir():
        raise SurveyError(root, [f"{root}: not a folder (give --survey the folder holding survey.yaml)"])

    meta = _read_meta(root / "survey.yaml", problems)
    frames = _read_frames(root, problems)
    sensors: dict[str, object] = {}
    sensor_files: dict[str, Path] = {}
    if meta is not None and meta.ros is not None:
        _read_ros(root, meta.ros, sensors, sensor_files, problems)
    else:
        for stream in SENSOR_COLUMNS:
            df, path = _read_sensor(root, stream, problems)
            if df is not None:
                sensors[stream] = df
                sensor_files[stream] = path
    ref_traj = root / "reference" / "trajectory.csv"
    ref_traj = ref_traj if ref_traj.is_file() else None
    if ref_traj is not None:
        _read_csv_checked(ref_traj, REFERENCE_COLUMNS, (), problems)
    ref_sparse = root / "reference" / "sparse"
    if ref_sparse.is_dir():
        have = {p.stem for p in ref_sparse.iterdir()}
        if not {"cameras", "images", "points3D"} <= have:
            problems.append(
                f"{ref_sparse}: not a COLMAP model (needs cameras, images, points3D as .bin or .txt; found {sorted(have)})"
            )
    else:
        ref_sparse = None
    if problems:
        raise SurveyError(root, problems)
    survey = Survey(root, meta, frames, sensors, sensor_files, ref_traj, ref_sparse)
    logger.info(
        "survey %s: %d frames, %s", meta.name, len(frames),
        ", ".join(f"{k} {len(v)} rows" for k, v in sensors.items()),
    )
    return survey


def _read_meta(path: Path, problems: list[str]) -> SurveyMeta | None:
    if not path.is_file():
        problems.append(f"{path}: missing (copy configs/survey-template.yaml there and fill it in)")
        return None
    try:
        data = path.read_bytes()
    except OSError as e:
        problems.append(f"{path}: cannot be read ({e.strerror or e})")
        return None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        problems.append(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); save it as UTF-8")
        return None
    try:
        raw = load_yaml(text)
    except YamlProblem as e:
        line = f":{e.line}" if e.line else ""
        problems.append(f"{path}{line}: not valid YAML ({e.reason})")
        return None
    if not isinstance(raw, dict):
        problems.append(f"{path}: must be a mapping of keys (name, camera, extrinsics, ...)")
        return None
    try:
        return SurveyMeta.model_validate(raw)
    except ValidationError as e:
        lines = _yaml_key_lines(text)
        for err in e.errors():
            key = ".".join(str(p) for p in err["loc"])
            line = lines.get(key) or lines.get(key.rsplit(".", 1)[0])
            where = f"{path}:{line}" if line else str(path)
            msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
            got = "" if err["type"] == "missing" else f" (got {_shown(err.get('input'))})"
            problems.append(f"{where}: key {key}: {msg}{got}")
        return None


def _shown(value) -> str:
    """repr of a value for a message, cut at 200 characters (storage.config_base.safe_repr)."""
    return safe_repr(value, 200)


def _yaml_key_lines(text: str) -> dict[str, int]:
    """Map dotted key -> 1-based line number, for error messages."""
    out: dict[str, int] = {}
    try:
        node = yaml.compose(text)
    except (yaml.YAMLError, RecursionError):
        return out
    seen: set[int] = set()

    def walk(n, prefix):
        if isinstance(n, yaml.MappingNode) and id(n) not in seen:   # an alias may point back up (&a {b: *a})
            seen.add(id(n))
            for k, v in n.value:
                key = f"{prefix}.{k.value}" if prefix else str(k.value)
                out[key] = k.start_mark.line + 1
                walk(v, key)

    walk(node, "")
    return out


_STAMP_RE = re.compile(r"^(\d+)$")


def _read_frames(root: Path, problems: list[str]) -> list[Frame]:
    img_dir = root / "images"
    if not img_dir.is_dir():
        problems.append(f"{img_dir}: missing (RAW or developed frames go there)")
        return []
    csv = img_dir / "images.csv"
    alt_csv = root / "images.csv"
    csv = csv if csv.is_file() else (alt_csv if alt_csv.is_file() else None)
    frames: list[Frame] = []
    if csv is not None:
        df = _read_csv_checked(csv, ("stamp_s", "file"), (), problems, numeric=("stamp_s",))
        if df is not None:
            listed = []
            for i, row in enumerate(df.itertuples(index=False), start=2):
                p = img_dir / str(row.file)
                if not _is_file(p):
                    problems.append(f"{csv}:{i}: file {row.file} not found in {img_dir}")
                else:
                    listed.append((i, float(row.stamp_s), p))
            for (i, stamp_s, p), probe in zip(listed, probe_images([p for _, _, p in listed])):
                if probe.kind is None:
                    problems.append(f"{csv}:{i}: {p}: {probe.reason}")
                else:
                    frames.append(Frame(stamp_s, p))
    else:
        files = [p for p in sorted(img_dir.iterdir()) if p.is_file() and not p.name.startswith(".")]
        for p, probe in zip(files, probe_images(files)):
            if probe.kind is None:
                problems.append(f"{p}: {probe.reason}")
                continue
            m = _STAMP_RE.match(p.stem)
            if not m:
                problems.append(
                    f"{p}: name is not <stamp_ns>.<ext>; rename it or list frames in images/images.csv (stamp_s,file)"
                )
                continue
            frames.append(Frame(int(m.group(1)) * 1e-9, p))
    if not frames and not any(str(img_dir) in q for q in problems):
        problems.append(f"{img_dir}: holds no frames")
    frames.sort(key=lambda f: f.stamp_s)
    for a, b in zip(frames, frames[1:]):
        if a.stamp_s == b.stamp_s:
            problems.append(f"{img_dir}: frames {a.path.name} and {b.path.name} have the same stamp {a.stamp_s}")
    return frames


class ImageProbe(NamedTuple):
    kind: Literal["raw", "developed", "empty"] | None   # None: nothing reads it
    reason: str                                          # why nothing reads it ("" otherwise)


def probe_image(path: Path) -> ImageProbe:
    """Which reader takes the file, from its headers only (no pixel is decoded).

    LibRaw first: ``rawpy.imread`` runs LibRaw's open (identify: the format is recognised
    from the headers, the raw data is unpacked lazily, later) — 0.4 ms for a 4 MB DNG,
    0.05 ms to refuse a PNG. A TIFF-based RAW also passes OpenCV's signature check (as its
    thumbnail), hence LibRaw first. Then ``cv2.haveImageReader`` (the file signature: PNG,
    TIFF, JPEG, …). An empty file is a frame whose write failed: develop reports it."""
    import cv2
    import rawpy

    try:
        if path.stat().st_size == 0:
            return ImageProbe("empty", "")
        with rawpy.imread(str(path)):
            return ImageProbe("raw", "")
    except rawpy.LibRawError as e:
        libraw = f"{type(e).__name__}: {e.args[0].decode(errors='replace') if e.args and isinstance(e.args[0], bytes) else e}"
    except OSError as e:
        return ImageProbe(None, f"cannot be read ({e.strerror or e})")
    if cv2.haveImageReader(str(path)):
        return ImageProbe("developed", "")
    return ImageProbe(None, f"no reader can read it: LibRaw does not take it as a RAW ({libraw}) and no OpenCV "
                            "reader takes it (not a PNG/TIFF/JPEG/… image); remove it from the folder or convert it")


def probe_images(paths: list[Path]) -> list[ImageProbe]:
    """:func:`probe_image` of each path, in order; threads (LibRaw's open releases the GIL)."""
    if len(paths) < 32:
        return [probe_image(p) for p in paths]
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
        return list(ex.map(probe_image, paths))


def _is_file(p: Path) -> bool:
    """p.is_file(), False also where the path cannot be looked up (a name too long: ENAMETOOLONG)."""
    try:
        return p.is_file()
    except OSError:
        return False


def _read_sensor(root: Path, stream: str, problems: list[str]):
    base = root / "sensors" / stream
    csv, pq = base.with_suffix(".csv"), base.with_suffix(".parquet")
    path = csv if csv.is_file() else (pq if pq.is_file() else None)
    if path is None:
        problems.append(f"{csv}: missing (or {pq.name}, or a ROS bag named in survey.yaml ros.bag)")
        return None, None
    required, optional = SENSOR_COLUMNS[stream]
    df = _read_csv_checked(path, required, optional, problems)
    if df is None:
        return None, path
    if stream == "pressure" and not ({"depth_m", "pressure_pa"} & set(df.columns)):
        problems.append(f"{path}: needs a depth_m or a pressure_pa column (has {list(df.columns)})")
    return df, path


def _read_csv_checked(path, required, optional, problems, numeric=None):
    """Read a CSV/Parquet table and check columns, numbers and stamp order.

    Reports rows by their line in the file (header = line 1)."""
    import pandas as pd

    unreadable: tuple[type[BaseException], ...] = (OSError, ValueError, pd.errors.ParserError)
    if path.suffix == ".parquet":
        import pyarrow

        unreadable += (pyarrow.ArrowException,)   # its ArrowTypeError, ArrowNotImplementedError, ...
    try:
        if path.suffix == ".parquet":
            df = pd.read_parquet(path)
        else:
            with warnings.catch_warnings():
                # rows longer than the header: by default pandas takes their first field(s) for row names
                # and shifts every column by one; index_col=False drops the extra fields with this warning
                warnings.simplefilter("error", pd.errors.ParserWarning)
                df = pd.read_csv(path, skipinitialspace=True, index_col=False)
    except pd.errors.ParserWarning:
        problems.append(f"{path}: rows have more fields than the header has names; name every column in the "
                        f"header or delete the extra fields")
        return None
    except unreadable as e:
        problems.append(f"{path}: cannot be read as a table ({e})")
        return None
    df.columns = [str(c).strip() for c in df.columns]
    n_before = len(problems)
    names = list(df.columns)
    for c in dict.fromkeys((*required, *optional, *(numeric or ()))):
        # pandas renames a repeated header name c to c.1, c.2, ... (a CSV); stripping spaces makes names equal
        n = names.count(c) + sum(1 for x in names if re.fullmatch(re.escape(c) + r"\.\d+", x)
                                 and path.suffix != ".parquet")
        if c in names and n > 1:
            problems.append(f"{path}: column {c} appears {n} times in the header (spaces around names do not "
                            f"count; has {names}); keep one")
    if len(problems) > n_before:
        return None
    missing = [c for c in required if c not in df.columns]
    if missing:
        problems.append(f"{path}: missing column(s) {missing} (has {list(df.columns)}; needs {list(required)})")
        return None
    if len(df) == 0:
        problems.append(f"{path}: has a header but no rows")
        return None
    cols = numeric if numeric is not None else [c for c in (*required, *optional) if c in df.columns]
    for c in cols:
        if df[c].dtype.kind in "mM":   # Parquet datetime64 / timedelta64: to_numeric would give nanoseconds
            what = "dates" if df[c].dtype.kind == "M" else "durations"
            problems.append(f"{path}: column {c} holds {what} ({df[c].dtype}), not seconds; write it as "
                            f"float seconds (e.g. (t - t0).total_seconds())")
            continue
        try:
            vals = pd.to_numeric(df[c], errors="coerce")
        except OverflowError:   # a Python int past float64 (a CSV cell of hundreds of digits)
            vals = pd.to_numeric(df[c].map(_int_as_float), errors="coerce")
        bad = np.flatnonzero(vals.isna().to_numpy() & df[c].notna().to_numpy())
        nan = np.flatnonzero(df[c].isna().to_numpy())
        if c == "valid":
            nan = nan[:0]
        inf = np.flatnonzero(np.isinf(vals.to_numpy(np.float64, na_value=np.nan)))
        for kind, idx in (("is not a number", bad), ("is empty or NaN", nan), ("is infinite (or too large)", inf)):
            if len(idx):
                lines = ", ".join(str(i + 2) for i in idx[:5]) + (" …" if len(idx) > 5 else "")
                problems.append(f"{path}: column {c} {kind} at line(s) {lines} ({len(idx)} row(s)); fix or delete those rows")
        df[c] = vals
    if len(problems) == n_before and "stamp_s" in df.columns:
        st = df["stamp_s"].to_numpy(np.float64)
        back = np.flatnonzero(np.diff(st) <= 0)
        if len(back):
            lines = ", ".join(f"{i + 3} ({st[i + 1]:.6f} after {st[i]:.6f})" for i in back[:3])
            problems.append(
                f"{path}: stamp_s is not strictly increasing at line(s) {lines}"
                f"{' …' if len(back) > 3 else ''} ({len(back)} place(s)); sort the file and drop duplicate rows"
            )
    return df


def _int_as_float(v):
    """A cell for pd.to_numeric: an int too large for a float64 is ±inf (then reported as infinite)."""
    if isinstance(v, int) and not isinstance(v, bool):
        try:
            return float(v)
        except OverflowError:
            return np.inf if v > 0 else -np.inf
    return v


def _read_ros(root: Path, ros: RosSource, sensors, sensor_files, problems) -> None:
    """Sensor streams from a ROS 1 / ROS 2 bag (rosbags), converted to the CSV schema."""
    import pandas as pd

    bag = root / ros.bag
    try:
        there = bag.exists()
    except OSError as e:   # e.g. a name longer than the file system takes
        problems.append(f"{_shown(str(bag))}: cannot be opened ({e.strerror or e}; named by survey.yaml ros.bag)")
        return
    if not there:
        problems.append(f"{bag}: missing (named by survey.yaml ros.bag)")
        return
    try:
        from rosbags.highlevel import AnyReader
    except ImportError as e:  # pragma: no cover - declared dependency
        problems.append(f"{bag}: rosbags is not installed ({e})")
        return
    rows: dict[str, list] = {k: [] for k in ros.topics}
    try:
        with AnyReader([bag]) as reader:
            by_topic = {v: k for k, v in ros.topics.items()}
            conns = [c for c in reader.connections if c.topic in by_topic]
            found = {c.topic for c in conns}
            for t in ros.topics.values():
                if t not in found:
                    problems.append(f"{bag}: topic {t} not in the bag (has {sorted(c.topic for c in reader.connections)})")
            for conn, _t, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                stream = by_topic[conn.topic]
                rows[stream].append(_ros_row(stream, msg))
    except Exception as e:  # rosbags raises several unrelated types
        problems.append(f"{bag}: cannot be read as a ROS bag ({e})")
        return
    cols = {s: SENSOR_COLUMNS[s][0] + (("altitude_m",) if s == "dvl" else ()) for s in rows}
    cols["pressure"] = ("stamp_s", "pressure_pa")
    for stream, r in rows.items():
        if r:
            sensors[stream] = pd.DataFrame(r, columns=cols[stream]).sort_values("stamp_s", kind="stable").reset_index(drop=True)
            sensor_files[stream] = bag


def _ros_row(stream, msg):
    st = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    if stream == "imu":
        w, a = msg.angular_velocity, msg.linear_acceleration
        return (st, w.x, w.y, w.z, a.x, a.y, a.z)
    if stream == "dvl":
        tw = msg.twist.twist if hasattr(msg.twist, "twist") else msg.twist
        v = tw.linear
        return (st, v.x, v.y, v.z, 1, float("nan"))
    return (st, float(msg.fluid_pressure))
