"""``reefmap export``: a run's map and poses in the formats the field's tools open
(docs/ARCHITECTURE.md "Stage graph", row "export").

What is exported comes from the artifacts of one run (the latest by default: the stage
keys its journal recorded, ``runs/<id>/events.jsonl``, looked up in the artifact store):

- ``ply``: ``DIR/map.ply``, the ``splat`` stage's map, a standard 3DGS PLY (the property
  names of graphdeco-inria/gaussian-splatting ``save_ply``, stages/splat/ply.py), checked
  with plyfile before it is copied.
- ``tum``: ``DIR/<trajectory>.tum`` for each trajectory the run has: ``reference``,
  ``truth`` (the survey's reference/ and truth/ files), ``ekf`` (T_odom_body · T_body_cam),
  ``graph``, ``splat`` (the loop's trajectory) and ``splat_map`` (the poses the map is built with; T_world_cam each). Lines
  ``stamp tx ty tz qx qy qz qw`` (Sturm et al. 2012, evo's ``tum`` format). One clock for
  all: the frames' stamps (the common clock, ``ingest/frames.parquet``). A reference or
  truth row is written at the stamp of the frame evaluate_trajectory associates it with
  (its ``image`` column first, else its stamp on the common clock, docs/ARCHITECTURE.md "Survey
  folder": reference stamps + clock_offsets_s.camera); rows that match no frame are left
  out of the TUM file (the Parquet table keeps them). So ``evo_ape tum DIR/reference.tum
  DIR/graph.tum -a`` pairs exactly the poses evaluate_trajectory pairs and gives its
  ``graph.ate_m``.
- ``colmap``: ``DIR/sparse/0/`` (cameras.bin, images.bin, points3D.bin, + rigs/frames)
  written by pycolmap, and the rectified crops in ``DIR/images/<stem>.png``: the layout
  gsplat's and nerfstudio's COLMAP loaders read. One PINHOLE camera, the rectified crop K
  (rectify ``intrinsics.json`` "crop"); one image per frame with a pose and a crop, at the
  refined poses (``splat`` if the run has it, else ``graph``), ``cam_from_world =
  T_world_cam⁻¹``; points3D = the map's Gaussian means with their colours
  (rgb = 0.5 + C0 · f_dc, C0 = 0.28209479 the SH degree-0 constant, as 3DGS's ``SH2RGB``),
  no tracks.
- ``nerfstudio``: ``DIR/transforms.json`` (+ ``DIR/images/``, ``DIR/sparse_pc.ply``).
  nerfstudio's camera is OpenGL (x right, y up, z backward); ours is OpenCV (x right,
  y down, z forward), so ``transform_matrix = T_world_cam · diag(1, -1, -1, 1)`` (flip the
  camera's y and z axes; nerfstudio docs "Data conventions", and its own COLMAP converter
  ``colmap_utils.colmap_to_json`` does the same flip).
- ``parquet``: ``DIR/parquet/trajectory_<name>.parquet`` (stamp_s, name, x, y, z, qw, qx,
  qy, qz and the trajectory's own per-frame columns, e.g. sigma_pos_m), ``figures.parquet``
  (one row per stage figure), ``frames_<stage>.parquet`` (the per-frame figures of each
  per-item stage, from the journal) and the artifacts' own per-frame / per-method tables
  (``<stage>_<file>.parquet``).
- ``products``: ``DIR/products/``, the ``products`` stage's rasters as they are (cloud-optimised
  GeoTIFFs in the tag frame's engineering CRS: ``orthomosaic.tif``, ``dem.tif``, ``coverage.tif``,
  ``slope.tif``, ``rugosity.tif``), ``products.json``, and ``utm/*.tif`` when the survey gives the
  tag's latitude / longitude; each GeoTIFF checked with rasterio (CRS, transform) before it is copied.

A missing artifact (no splat stage yet, a run stopped by ``run.until``, a failed stage)
is named in :attr:`ExportReport.missing`, and everything that exists is exported.
"""
from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from storage import formats
from storage.errors import ReefMapError
from storage.store import ArtifactStore, Manifest

logger = logging.getLogger(__name__)

FORMATS = ("ply", "colmap", "nerfstudio", "tum", "parquet", "products")
POSE_COLS = ["x", "y", "z", "qw", "qx", "qy", "qz"]
SH_C0 = 0.28209479177387814          # Y_0^0, the SH degree-0 constant (3DGS utils/sh_utils.py)
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])   # OpenCV camera axes -> OpenGL (flip y and z)
TRAJECTORY_ORDER = ("reference", "truth", "ekf", "graph", "splat", "splat_map")
# artifacts' own tables of per-frame (or per-method) figures, copied by the parquet export
FIGURE_TABLES = (("landmark", "frames.parquet"), ("landmark", "detections.parquet"), ("graph", "tags.parquet"),
                 ("evaluate_trajectory", "ate.parquet"), ("splat", "ate.parquet"),
                 ("evaluate_render", "frames.parquet"), ("rings", "rings.parquet"))


# the stages whose artifacts an export reads
EXPORT_READS = ("ingest", "rectify", "landmark", "ekf", "graph", "evaluate_trajectory", "rings", "splat", "products",
                "evaluate_render")


class ExportError(ReefMapError):
    """An export cannot be made (no run in the workdir, an unknown format)."""


@dataclass(frozen=True)
class Trajectory:
    """One trajectory of a run, on the common clock (the frames' stamps)."""

    name: str                 # reference | truth | ekf | graph | splat | splat_map
    table: pd.DataFrame       # stamp_s [s], name (frame), x y z qw qx qy qz (T_world_cam), + extra columns
    tum_rows: np.ndarray      # [M] bool: the rows the TUM file carries (finite, matched to a frame)
    source: str               # the file it was read from

    @property
    def T_world_cam(self) -> np.ndarray:   # [N, 4, 4]
        from stages.geometry import poses_of

        return poses_of(self.table)


@dataclass(frozen=True)
class RunArtifacts:
    """The intact artifacts one run produced, by stage name."""

    run_id: str
    manifests: dict[str, Manifest]
    missing: dict[str, str]   # stage -> why it is not there (state in the run, or not in the store)
    borrowed: dict[str, str] = field(default_factory=dict)   # stage -> the earlier run it was taken from

    def get(self, stage: str) -> Manifest | None:
        return self.manifests.get(stage)


@dataclass
class ExportReport:
    run_id: str
    out: str
    written: dict[str, list[str]] = field(default_factory=dict)   # format -> files written
    missing: list[str] = field(default_factory=list)              # what could not be exported, and why
    notes: list[str] = field(default_factory=list)                # decisions (which poses, how many frames)

    def failed_formats(self, requested: Iterable[str]) -> list[str]:
        """The requested formats that wrote nothing."""
        return [f for f in requested if not self.written.get(f)]


# -- the run's artifacts ----------------------------------------------------------------
def parse_formats(spec: str | Iterable[str]) -> list[str]:
    """``"tum,colmap"`` -> ["tum", "colmap"]; ExportError naming an unknown one."""
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    out = [f.strip().lower() for f in items if f.strip()]
    bad = [f for f in out if f not in FORMATS]
    if bad or not out:
        raise ExportError(f"--format {spec!r}: unknown format(s) {bad or ['(none)']}; "
                          f"choose one or more of {', '.join(FORMATS)}, comma-separated")
    return list(dict.fromkeys(out))


def run_artifacts(workdir: str | Path, run_id: str | None = None, earlier_runs: bool = True) -> RunArtifacts:
    """The manifests of the stages the run finished (done or cached), checked in the store
    (``fast`` verification: a damaged artifact is reported missing, never exported).

    With ``earlier_runs``, a stage the run did not finish (a run of one group, a run stopped
    by run.until) is taken from the newest earlier run that finished it, provided it is the
    artifact the run's own stages read (same content digest as their ``inputs`` record under
    that stage's name); :attr:`RunArtifacts.borrowed` names each such stage and its run."""
    from flows.runs import run_status

    workdir = Path(workdir)
    st = run_status(workdir, run_id)
    if st.get("run_id") is None:
        raise ExportError(f"no run in workdir {workdir} (runs/latest is missing): run `reefmap run` first")
    store = ArtifactStore(workdir)
    manifests, missing = _finished(store, st)
    for name in EXPORT_READS:
        if name not in manifests and name not in missing:
            missing[name] = "not run"
    borrowed: dict[str, str] = {}
    if earlier_runs and missing:
        runs = sorted((p.name for p in (workdir / "runs").iterdir() if p.is_dir() and p.name < st["run_id"]),
                      reverse=True)
        for rid in runs:
            found, _ = _finished(store, run_status(workdir, rid))
            for name, m in found.items():
                if name in missing and _consistent(name, m, manifests):
                    manifests[name] = m
                    borrowed[name] = rid
                    missing.pop(name)
            if not missing:
                break
    if earlier_runs and missing:
        _follow_inputs(store, manifests, missing, borrowed)
    return RunArtifacts(st["run_id"], manifests, missing, borrowed)


def _follow_inputs(store: ArtifactStore, manifests: dict[str, Manifest], missing: dict[str, str],
                   borrowed: dict[str, str]) -> None:
    """Stages no run journalled, found in the store by the digest the chosen artifacts read
    them with (``inputs[stage]``), transitively (splat -> ingest, rings -> graph -> ekf ...)."""
    grew = True
    while grew and missing:
        grew = False
        for name in list(missing):
            want = {c.inputs.get(name) for c in manifests.values() if isinstance(c.inputs.get(name), str)}
            if len(want) != 1:
                continue
            m = _by_digest(store, name, want.pop())
            if m is not None:
                manifests[name] = m
                borrowed[name] = "the store (an input of this run's artifacts)"
                missing.pop(name)
                grew = True


def _by_digest(store: ArtifactStore, stage: str, digest: str) -> Manifest | None:
    d = store.root / stage
    if not d.is_dir():
        return None
    for a in sorted(d.iterdir()):
        try:
            body = json.loads((a / "manifest.json").read_text())
        except (OSError, ValueError):
            continue
        if body.get("digest") == digest and body.get("item") is None:
            return store.lookup(stage, a.name, verify="fast")
    return None


def _finished(store: ArtifactStore, st: dict) -> tuple[dict[str, Manifest], dict[str, str]]:
    manifests, missing = {}, {}
    for name, s in st["stages"].items():
        if s["state"] not in ("done", "cached") or not s.get("key"):
            missing[name] = s.get("reason") or s["state"]
            continue
        m = store.lookup(name, s["key"], verify="fast")
        if m is None:
            missing[name] = f"artifact {name}/{s['key']} is not in the store (deleted or damaged)"
        else:
            manifests[name] = m
    return manifests, missing


def _consistent(name: str, m: Manifest, chosen: dict[str, Manifest]) -> bool:
    """``m`` is what every chosen artifact that names ``name`` among its inputs read."""
    return all(c.inputs.get(name) in (None, m.digest) for c in chosen.values() if isinstance(c.inputs.get(name), str))


def why_missing(arts: RunArtifacts, stage: str) -> str:
    why = arts.missing.get(stage)
    if why == "not run" or not why:
        return f"run {arts.run_id} has no {stage} stage (nor an earlier run, nor an input of its artifacts)"
    return f"stage {stage} is {why} in run {arts.run_id}"


# -- trajectories -----------------------------------------------------------------------
def trajectories(arts: RunArtifacts, report: ExportReport | None = None) -> dict[str, Trajectory]:
    """Every trajectory of the run, in TRAJECTORY_ORDER (what is missing goes to ``report``)."""
    from flows.nodes.navigation import associate_reference, reference_trajectories
    from stages.geometry import poses_of
    from storage.artifacts import IngestArtifact
    from stages.ekf import pose_rows
    from stages.evaluate_trajectory import EvaluateTrajectorySection

    def miss(msg: str) -> None:
        if report is not None:
            report.missing.append(msg)
        logger.warning("export: %s", msg)

    out: dict[str, Trajectory] = {}
    ingest = arts.get("ingest")
    if ingest is None:
        miss(f"every trajectory: {why_missing(arts, 'ingest')} (its frames and survey.json give the clock)")
        return out
    survey = IngestArtifact(ingest).survey
    frames = formats.read_table(ingest.path("frames.parquet"))
    fst = frames["stamp_s"].to_numpy(float)
    ev = arts.get("evaluate_trajectory")
    max_diff_s = float((ev.config if ev else {}).get("max_time_diff_s", EvaluateTrajectorySection().max_time_diff_s))
    # reference / truth: associated with the frames exactly as evaluate_trajectory does
    refs = reference_trajectories(survey)
    for against in ("reference", "truth"):
        if against not in refs:
            miss(f"{against}.tum: the survey has no {'reference' if against == 'reference' else 'truth'}"
                 f"/trajectory.csv")
            continue
        path, df, offset_s = refs[against]
        tab = pd.DataFrame({"stamp_s": df["stamp_s"].to_numpy(float) + offset_s, "name": "",
                            **{c: df[c].to_numpy(float) for c in POSE_COLS}})
        tab["frame_stamp_s"] = np.nan
        try:
            a = associate_reference(against, path, df, offset_s, frames, max_diff_s)
        except ReefMapError as e:
            miss(f"{against}.tum: {e}")
            continue
        tab.loc[a.ref_index, "name"] = frames["name"].astype(str).to_numpy()[a.frame_index]
        tab.loc[a.ref_index, "frame_stamp_s"] = fst[a.frame_index]
        if "image" in df.columns:
            tab["image"] = df["image"].to_numpy()
        # the TUM file: matched rows at their frame's stamp (one clock with the estimates)
        out[against] = Trajectory(against, tab, tab["frame_stamp_s"].notna().to_numpy(), str(path))
        if report is not None:
            report.notes.append(f"{against}: {len(a.frame_index)} of {len(df)} rows matched a frame "
                                f"({a.by_image} by image, {a.by_stamp} by stamp)")
    ekf = arts.get("ekf")
    if ekf is not None:
        odo = formats.read_table(ekf.path("odometry_T_odom_body.parquet"))
        T = poses_of(odo) @ survey.extrinsic("camera")
        tab = pd.DataFrame({"stamp_s": odo["stamp_s"].to_numpy(float), "name": odo["name"].astype(str).to_numpy(),
                            **pose_rows(T)})
        for c in ("sigma_pos_m", "imu_segment"):
            if c in odo.columns:
                tab[c] = odo[c].to_numpy()
        out["ekf"] = _estimate("ekf", tab, ekf.path("odometry_T_odom_body.parquet"))
    else:
        miss(f"ekf.tum: {why_missing(arts, 'ekf')}")
    graph = arts.get("graph")
    if graph is not None:
        out["graph"] = _estimate("graph", formats.read_table(graph.path("trajectory.parquet")),
                                 graph.path("trajectory.parquet"))
    else:
        miss(f"graph.tum: {why_missing(arts, 'graph')}")
    splat = arts.get("splat")
    if splat is not None:
        for name, file in (("splat", "trajectory.parquet"), ("splat_map", "trajectory_map.parquet")):
            if splat.path(file).is_file():
                out[name] = _estimate(name, formats.read_table(splat.path(file)), splat.path(file))
    else:
        miss(f"splat.tum: {why_missing(arts, 'splat')}")
    return {k: out[k] for k in TRAJECTORY_ORDER if k in out}


def _estimate(name: str, df: pd.DataFrame, source: Path) -> Trajectory:
    """An estimate table (stamp_s, name, x..qz, extras); list-valued columns (cov_6x6) are kept."""
    tab = df.copy()
    tab["name"] = tab["name"].astype(str)
    finite = np.isfinite(tab[["stamp_s", *POSE_COLS]].to_numpy(float)).all(axis=1)
    return Trajectory(name, tab.reset_index(drop=True), finite, str(source))


def tum_rows(traj: Trajectory) -> np.ndarray:
    """[M, 8] stamp tx ty tz qx qy qz qw of the TUM file, sorted by stamp."""
    t = traj.table[traj.tum_rows]
    stamp = (t["frame_stamp_s"] if "frame_stamp_s" in t.columns else t["stamp_s"]).to_numpy(float)
    rows = np.column_stack([stamp, t[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(float)])
    return rows[np.argsort(rows[:, 0], kind="stable")]


def write_tum(path: str | Path, rows: np.ndarray) -> Path:
    """TUM text (Sturm et al. 2012): ``stamp tx ty tz qx qy qz qw`` per line."""
    with open(path, "w") as f:
        for r in rows:
            f.write(" ".join(f"{v:.9f}" for v in r) + "\n")
    return Path(path)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamp_s [N], xyz [N, 3], quat_wxyz [N, 4]) of a TUM file."""
    a = np.loadtxt(path, ndmin=2)
    return a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]]


# -- the map ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MapPoints:
    xyz: np.ndarray      # [N, 3] Gaussian means, world frame [m]
    rgb: np.ndarray      # [N, 3] uint8 colours (SH degree 0 -> RGB)


def read_map(path: Path) -> MapPoints:
    """Means and colours of a 3DGS PLY (rgb = 0.5 + C0 · f_dc, clipped; 3DGS ``SH2RGB``)."""
    f = formats.read_ply(path)
    need = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2")
    lack = [k for k in need if k not in f]
    if lack:
        raise ExportError(f"{path} is not a 3DGS PLY: vertex properties {lack} are missing")
    xyz = np.stack([f["x"], f["y"], f["z"]], 1).astype(np.float64)
    dc = np.stack([f["f_dc_0"], f["f_dc_1"], f["f_dc_2"]], 1).astype(np.float64)
    rgb = np.clip(np.round((0.5 + SH_C0 * dc) * 255.0), 0, 255).astype(np.uint8)
    return MapPoints(xyz, rgb)


def check_3dgs_ply(path: Path) -> int:
    """The Gaussian count of a standard 3DGS PLY; ExportError naming what it lacks."""
    from plyfile import PlyData

    from stages.splat.ply import PLY_PROPERTIES

    try:
        v = PlyData.read(str(path))["vertex"]
    except Exception as e:  # plyfile raises several types
        raise ExportError(f"cannot read the map {path}: {e}") from e
    lack = [p for p in PLY_PROPERTIES if p not in v.data.dtype.names]
    if lack:
        raise ExportError(f"map {path} lacks the 3DGS vertex properties {lack}")
    return int(v.count)


# -- cameras and images ----------------------------------------------------------------------
@dataclass(frozen=True)
class Pinhole:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


def rectified_frames(arts: RunArtifacts) -> tuple[Pinhole | None, dict[str, Path], str | None]:
    """(the crop pinhole, frame name -> crop.png, why not) from the rectify artifacts."""
    rect = arts.get("rectify")
    if rect is None:
        return None, {}, why_missing(arts, "rectify")
    t = formats.read_table(rect.path("frames.parquet"))
    crops: dict[str, Path] = {}
    cam = None
    for name, ok, art in zip(t["name"].astype(str), t["ok"], t["artifact"]):
        if not ok:
            continue
        d = Path(rect.root).parent / Path(art).name   # a sibling in the store (the workdir may have moved)
        if not (d / "intrinsics.json").is_file() or not (d / "crop.png").is_file():
            continue
        if cam is None:
            c = formats.read_json(d / "intrinsics.json")["crop"]
            K = np.asarray(c["K"], float)
            cam = Pinhole(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(c["width"]), int(c["height"]))
        crops[name] = d / "crop.png"
    if cam is None:
        return None, {}, f"no rectified frame of run {arts.run_id} has its intrinsics.json and crop.png"
    return cam, crops, None


def image_name(frame: str) -> str:
    """The exported image file of a frame: its stem + .png (the crops are PNG)."""
    return Path(frame).stem + ".png"


@dataclass(frozen=True)
class PosedFrames:
    names: list[str]            # frame names
    T_world_cam: np.ndarray     # [N, 4, 4]
    source: str                 # splat | graph


def refined_poses(trajs: dict[str, Trajectory], crops: dict[str, Path]) -> PosedFrames | None:
    """The poses the map is built with (splat_map), else the loop's (splat), else the graph's, of the
    frames that have a rectified crop."""
    for src in ("splat_map", "splat", "graph"):
        t = trajs.get(src)
        if t is None:
            continue
        keep = t.tum_rows & t.table["name"].isin(list(crops)).to_numpy()
        tab = t.table[keep].drop_duplicates("name")
        T = Trajectory(src, tab, np.ones(len(tab), bool), t.source).T_world_cam
        return PosedFrames(tab["name"].tolist(), T, src)
    return None


def _copy_images(out: Path, names: list[str], crops: dict[str, Path]) -> list[str]:
    d = out / "images"
    d.mkdir(parents=True, exist_ok=True)
    written = []
    for n in names:
        dst = d / image_name(n)
        shutil.copyfile(crops[n], dst)
        written.append(str(dst))
    return written


# -- writers -------------------------------------------------------------------------------
def write_colmap(out_dir: Path, cam: Pinhole, names: list[str], T_world_cam: np.ndarray,
                 points: MapPoints | None) -> Path:
    """A COLMAP model (pycolmap binary) of one PINHOLE camera and one image per pose.

    T_world_cam: [N, 4, 4] OpenCV camera (COLMAP's own convention); COLMAP stores
    cam_from_world = T_world_cam⁻¹."""
    import pycolmap

    from stages.geometry import invert_T

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=cam.width, height=cam.height,
                             params=[cam.fx, cam.fy, cam.cx, cam.cy])
    rec.add_camera_with_trivial_rig(camera)
    T_cam_world = invert_T(np.asarray(T_world_cam, float))
    for i, (n, T) in enumerate(zip(names, T_cam_world), start=1):
        img = pycolmap.Image(name=image_name(n), camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.ascontiguousarray(T[:3, :4])))
    if points is not None:
        for p, c in zip(points.xyz, points.rgb):
            rec.add_point3D(p, pycolmap.Track(), c)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(out_dir))
    return out_dir


def nerfstudio_transforms(cam: Pinhole, names: list[str], T_world_cam: np.ndarray,
                          ply_file: str | None) -> dict[str, Any]:
    """nerfstudio's transforms.json: OpenGL camera-to-world = T_world_cam · diag(1, -1, -1, 1)."""
    frames = [{"file_path": f"images/{image_name(n)}", "transform_matrix": (T @ CV_TO_GL).tolist()}
              for n, T in zip(names, np.asarray(T_world_cam, float))]
    d: dict[str, Any] = {"camera_model": "OPENCV", "fl_x": cam.fx, "fl_y": cam.fy, "cx": cam.cx, "cy": cam.cy,
                         "w": cam.width, "h": cam.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
                         "frames": frames}
    if ply_file:
        d["ply_file_path"] = ply_file
    return d


def write_points_ply(path: Path, points: MapPoints) -> Path:
    """x y z (float) red green blue (uchar): the sparse_pc.ply nerfstudio's loaders read."""
    from plyfile import PlyData, PlyElement

    a = np.empty(len(points.xyz), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                         ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, i in zip("xyz", range(3)):
        a[k] = points.xyz[:, i]
    for k, i in zip(("red", "green", "blue"), range(3)):
        a[k] = points.rgb[:, i]
    PlyData([PlyElement.describe(a, "vertex")]).write(str(path))
    return path


def _json_cell(v: Any) -> Any:
    return v if isinstance(v, (int, float, str, bool)) or v is None else json.dumps(v, default=str)


def figure_tables(workdir: Path, run_id: str) -> dict[str, pd.DataFrame]:
    """figures (one row per stage figure) and frames_<stage> (per-item figures) of a run."""
    from flows.runs import run_status

    st = run_status(workdir, run_id)
    rows = []
    for stage, s in st["stages"].items():
        for k, v in (s.get("figures") or {}).items():
            rows.append({"stage": stage, "figure": k,
                         "value": float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan,
                         "value_json": json.dumps(v, default=str), "state": s["state"]})
    out = {"figures": pd.DataFrame(rows, columns=["stage", "figure", "value", "value_json", "state"])}
    for stage, s in st["stages"].items():
        per = s.get("per_item") or []
        if per:
            df = pd.DataFrame([{"item": r["item"], "state": r["state"], "key": r["key"],
                                **{k: _json_cell(v) for k, v in (r.get("figures") or {}).items()}} for r in per])
            for c in df.columns:   # a figure that is a number in one frame and text in another: all text
                kinds = {type(v) for v in df[c] if v is not None and not (isinstance(v, float) and np.isnan(v))}
                if len(kinds - {int, float}) and len(kinds) > 1:
                    df[c] = [None if v is None else json.dumps(v, default=str) for v in df[c]]
            out[f"frames_{stage.replace('.', '_')}"] = df
    return out


# -- the export --------------------------------------------------------------------------------
def export_run(workdir: str | Path, fmts: str | Iterable[str], out: str | Path, run_id: str | None = None,
               copy_images: bool = True) -> ExportReport:
    """Export the run's artifacts (the latest run by default) in ``fmts`` under ``out``."""
    fmts = parse_formats(fmts)
    workdir, out = Path(workdir), Path(out)
    arts = run_artifacts(workdir, run_id)
    rep = ExportReport(arts.run_id, str(out))
    for name, rid in arts.borrowed.items():
        rep.notes.append(f"{name}: from {rid if rid.startswith('the store') else 'run ' + rid} "
                         f"(run {arts.run_id} did not run it; the artifact its stages read)")
    out.mkdir(parents=True, exist_ok=True)
    trajs = trajectories(arts, rep) if {"tum", "parquet", "colmap", "nerfstudio"} & set(fmts) else {}
    splat = arts.get("splat")
    map_ply = splat.path("map.ply") if splat is not None and splat.path("map.ply").is_file() else None
    no_map = f"map: {why_missing(arts, 'splat')}" if splat is None else f"map: {splat.root} has no map.ply"
    if "ply" in fmts:
        if map_ply is None:
            rep.missing.append(f"map.ply: {no_map}")
        else:
            n = check_3dgs_ply(map_ply)
            shutil.copyfile(map_ply, out / "map.ply")
            rep.written["ply"] = [str(out / "map.ply")]
            rep.notes.append(f"map.ply: {n} Gaussians from {map_ply}")
    if "tum" in fmts:
        for name, t in trajs.items():
            rows = tum_rows(t)
            if len(rows):
                rep.written.setdefault("tum", []).append(str(write_tum(out / f"{name}.tum", rows)))
            else:
                rep.missing.append(f"{name}.tum: no finite pose matched to a frame in {t.source}")
    if {"colmap", "nerfstudio"} & set(fmts):
        _export_cameras(out, fmts, arts, trajs, map_ply, no_map, rep, copy_images)
    if "parquet" in fmts:
        d = out / "parquet"
        d.mkdir(parents=True, exist_ok=True)
        files = []
        for name, t in trajs.items():
            files.append(str(formats.write_table(d / f"trajectory_{name}.parquet", t.table)))
        for name, df in figure_tables(workdir, arts.run_id).items():
            files.append(str(formats.write_table(d / f"{name}.parquet", df)))
        for stage, file in FIGURE_TABLES:
            m = arts.get(stage)
            if m is not None and m.path(file).is_file():
                dst = d / f"{stage.replace('.', '_')}_{file}"
                shutil.copyfile(m.path(file), dst)
                files.append(str(dst))
        rep.written["parquet"] = files
    if "products" in fmts:
        export_products(arts, out / "products", rep)
    for f in fmts:
        logger.info("export %s: %d file(s)", f, len(rep.written.get(f, [])))
    return rep


def export_products(arts: RunArtifacts, out: Path, rep: ExportReport) -> None:
    """The products artifact's GeoTIFFs (+ utm/) and products.json, each GeoTIFF opened with rasterio
    first (a raster without a CRS or a transform is named in ``rep.missing``, not copied)."""
    import rasterio

    m = arts.get("products")
    if m is None:
        rep.missing.append(f"products: {why_missing(arts, 'products')} (products.enabled, run.until)")
        return
    files = []
    for src in sorted(m.path("").rglob("*.tif")) + [m.path("products.json")]:
        rel = src.relative_to(m.path(""))
        if src.suffix == ".tif":
            with rasterio.open(src) as ds:
                if ds.crs is None or ds.transform.is_identity:
                    rep.missing.append(f"products/{rel}: no CRS or geotransform in {src}")
                    continue
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, out / rel)
        files.append(str(out / rel))
    rep.written["products"] = files
    rep.notes.append(f"products: {len(files)} file(s) from {m.root} (open the .tif in QGIS: Layer > Add Layer > "
                     "Add Raster Layer)")


def _export_cameras(out: Path, fmts: list[str], arts: RunArtifacts, trajs: dict[str, Trajectory],
                    map_ply: Path | None, no_map: str, rep: ExportReport, copy_images: bool) -> None:
    cam, crops, why = rectified_frames(arts)
    wanted = [f for f in ("colmap", "nerfstudio") if f in fmts]
    if cam is None:
        rep.missing.extend(f"{f}: {why} (the camera model comes from it)" for f in wanted)
        return
    posed = refined_poses(trajs, crops)
    if posed is None or not posed.names:
        rep.missing.extend(f"{f}: no refined poses (neither splat nor graph) for the rectified frames"
                           for f in wanted)
        return
    rep.notes.append(f"cameras: {len(posed.names)} frames at the {posed.source} poses"
                     + ("" if posed.source == "splat" else " (no splat stage: the graph's)"))
    points = read_map(map_ply) if map_ply is not None else None
    if points is None:
        rep.missing.append(f"points3D / sparse_pc.ply: {no_map} (the model has cameras and images only)")
    images = _copy_images(out, posed.names, crops) if copy_images else []
    if "colmap" in fmts:
        d = write_colmap(out / "sparse" / "0", cam, posed.names, posed.T_world_cam, points)
        rep.written["colmap"] = sorted(str(p) for p in d.iterdir()) + images
    if "nerfstudio" in fmts:
        ply = None
        if points is not None:
            write_points_ply(out / "sparse_pc.ply", points)
            ply = "sparse_pc.ply"
        formats.write_json(out / "transforms.json", nerfstudio_transforms(cam, posed.names, posed.T_world_cam, ply))
        rep.written["nerfstudio"] = [str(out / "transforms.json")] + ([str(out / ply)] if ply else []) + images
