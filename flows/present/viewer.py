"""``reefmap view``: an interactive 3D viewer of a run, served by viser (a browser client over a
websocket; nothing here draws WebGL itself).

What it shows, all in the world frame (the tag's: origin at the tag centre, z up; docs/
ARCHITECTURE.md "Conventions"), taken from the artifacts of one run (the latest by default),
found exactly as ``reefmap export`` finds them (:func:`flows.present.export.run_artifacts`):

- the final Gaussians of the ``splat`` stage (``map.npz``, else ``map.ply``), isotropic SH-degree-0
  (stages/splat/gaussians.py): covariance = exp(log_scale)² · I, colour = clamp(0.5 + C0 · f_dc,
  0, 1) (3DGS ``SH2RGB``), opacity = sigmoid(logit). At most ``max_gaussians`` of them: the ones
  with the largest opacity × scale² (how much of the image a Gaussian covers, weighted by how
  opaque it is), so that a browser copes with a large map;
- the camera trajectories: ``graph`` (the pose graph's, ``graph/trajectory.parquet``) and ``loop``
  (the splat loop's, ``splat/trajectory.parquet``) as polylines in two colours, with a few camera
  frustums (OpenCV camera axes, as viser's frustums) of the loop's poses;
- the AprilTag: axes at the origin and its square (``landmark.size_m`` of survey.json);
- the ``products`` stage's orthomosaic (``orthomosaic.tif``, RGBA) as a textured ground layer at its
  grid bounds, at the median height of ``dem.tif``, when the run has that stage.
"""
from __future__ import annotations

import logging
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.products import rasters
from stages.splat.gaussians import PARAMS, rendered_params
from storage import formats
from storage.errors import ReefMapError
from storage.store import Manifest

logger = logging.getLogger(__name__)

DEFAULT_MAX_GAUSSIANS = 300_000  # a laptop GPU sorts this many splats at an interactive rate
MAX_TEXTURE_PX = 2048            # the ground layer's longest side sent to the browser (WebGL's safe texture size)
N_FRUSTUMS = 8
COLOURS = {"graph": (255, 140, 0), "loop": (0, 200, 255)}   # orange, cyan: neither is an axis colour
TAG_COLOUR = (255, 230, 0)
RUN_FIRST = "run the pipeline first: reefmap run --survey SURVEY --workdir {workdir}"


class ViewerError(ReefMapError):
    """The viewer cannot start (no workdir, no splat artifact, the port in use)."""


@dataclass(frozen=True)
class Splats:
    centers: np.ndarray      # [N, 3] m
    covariances: np.ndarray  # [N, 3, 3] m²
    rgbs: np.ndarray         # [N, 3] 0..1
    opacities: np.ndarray    # [N, 1] 0..1
    total: int               # how many the map has (N <= total)


@dataclass(frozen=True)
class GroundLayer:
    rgba: np.ndarray                           # [H, W, 4] uint8, row 0 at the largest y (north-up)
    bounds: tuple[float, float, float, float]  # (x0, y0, x1, y1) [m] of the grid's outer edges
    z: float                                   # [m] the DEM's median height
    source: str


@dataclass
class ViewerScene:
    run_id: str
    splats: Splats
    trajectories: dict[str, np.ndarray]        # name -> [N, 4, 4] T_world_cam, in stamp order
    fov_aspect: tuple[float, float]            # the camera's vertical fov [rad], width / height
    tag_size_m: float
    ground: GroundLayer | None
    notes: list[str] = field(default_factory=list)


# -- what to show ------------------------------------------------------------------------------
def select_gaussians(opacity: np.ndarray, log_scale: np.ndarray, max_n: int) -> np.ndarray:
    """Indices (ascending) of the ``max_n`` Gaussians with the largest opacity × scale², among the
    finite ones (all of them when there are no more than ``max_n``)."""
    score = np.asarray(opacity, np.float64).reshape(-1) * np.exp(2.0 * np.asarray(log_scale, np.float64).reshape(-1))
    ok = np.flatnonzero(np.isfinite(score))
    if len(ok) > max_n:
        ok = ok[np.argpartition(-score[ok], max_n - 1)[:max_n]]
    return np.sort(ok)


def read_splats(splat: Manifest, max_gaussians: int) -> Splats:
    """The splat artifact's final map (map.npz, else the 3DGS map.ply), at most ``max_gaussians``."""
    if splat.path("map.npz").is_file():
        z = np.load(splat.path("map.npz"))
        try:   # the parameters GaussianMap.to_npz_bytes saves
            arrays = {k: z[f"param/{k}"] for k in PARAMS}
        except KeyError as e:
            raise ViewerError(f"{splat.path('map.npz')} lacks {e} (not a map the splat stage wrote): rerun the "
                              "splat stage") from e
    elif splat.path("map.ply").is_file():
        from stages.splat.ply import from_ply_fields

        ply = splat.path("map.ply")
        arrays = from_ply_fields(formats.read_ply(ply), str(ply))
    else:
        raise ViewerError(f"the splat artifact {splat.root} has neither map.npz nor map.ply: rerun the splat stage")
    means, log_scales, op, rgb = rendered_params(arrays)
    keep = select_gaussians(op, log_scales, max_gaussians)
    cov = np.exp(2.0 * log_scales[keep])[:, None, None] * np.eye(3)[None]
    return Splats(means[keep].astype(np.float32), cov.astype(np.float32), rgb[keep].astype(np.float32),
                  op[keep, None].astype(np.float32), len(means))


def read_trajectory(path: Path) -> np.ndarray:
    """[N, 4, 4] T_world_cam of a trajectory table, in stamp order, finite rows only."""
    from stages.geometry import poses_of

    t = formats.read_table(path)
    cols = ["stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz"]
    lack = [c for c in cols if c not in t.columns]
    if lack:
        raise ViewerError(f"{path} lacks the columns {lack} of a trajectory table")
    t = t[np.isfinite(t[cols].to_numpy(float)).all(axis=1)].sort_values("stamp_s", kind="stable")
    return poses_of(t)


def read_ground(products: Manifest, max_px: int = MAX_TEXTURE_PX) -> GroundLayer:
    """The orthomosaic (RGBA, read at most ``max_px`` on its longest side through its overviews) at
    its grid bounds, at the median of the DEM's valid cells (read as decimated; 0 when it has none
    or no dem.tif)."""
    import rasterio
    from rasterio.enums import Resampling

    path = products.path("orthomosaic.tif")
    if not path.is_file():
        raise ViewerError(f"the products artifact {products.root} has no orthomosaic.tif: rerun the products stage")
    with rasterio.open(path) as src:
        t = src.transform
        if src.count != 4 or t.b != 0 or t.d != 0 or t.e >= 0:
            raise ViewerError(f"{path}: expected a north-up RGBA raster (4 bands, transform without rotation, "
                              f"negative y step); it has {src.count} bands and transform {tuple(t)[:6]}: rerun "
                              "the products stage")
        f = max(1.0, max(src.width, src.height) / max_px)
        shape = (4, max(1, round(src.height / f)), max(1, round(src.width / f)))
        rgba = src.read(out_shape=shape, resampling=Resampling.average)
        b = src.bounds
    z = 0.0
    dem = products.path("dem.tif")
    if dem.is_file():
        with rasterio.open(dem) as d:   # decimated like the image: a median needs no full-resolution DEM
            f = max(1.0, max(d.width, d.height) / max_px)
            h = d.read(1, masked=True, out_shape=(max(1, round(d.height / f)), max(1, round(d.width / f))),
                       resampling=Resampling.nearest).astype(np.float64)
        v = h.compressed()
        v = v[np.isfinite(v) & (v != rasters.NODATA)]
        if len(v):
            z = float(np.median(v))
    return GroundLayer(np.ascontiguousarray(np.moveaxis(rgba, 0, -1).astype(np.uint8)),
                       (float(b.left), float(b.bottom), float(b.right), float(b.top)), z, str(path))


def load_scene(workdir: str | Path, run_id: str | None = None,
               max_gaussians: int = DEFAULT_MAX_GAUSSIANS) -> ViewerScene:
    """Everything the viewer shows, read from the run's artifacts (ViewerError when there is no map)."""
    from flows.present.export import ExportError, run_artifacts, why_missing
    from storage.artifacts import IngestArtifact

    workdir = Path(workdir)
    if not workdir.is_dir():
        raise ViewerError(f"no workdir {workdir}: pass the --workdir of a `reefmap run`")
    if max_gaussians < 1:
        raise ViewerError(f"--max-gaussians {max_gaussians}: must be at least 1")
    try:
        arts = run_artifacts(workdir, run_id)
    except ExportError as e:
        raise ViewerError(f"nothing to view: {e} (reefmap run --survey SURVEY --workdir {workdir})") from e
    splat = arts.get("splat")
    if splat is None:
        raise ViewerError(f"no splat artifact to view ({why_missing(arts, 'splat')}): "
                          f"{RUN_FIRST.format(workdir=workdir)}")
    notes: list[str] = []
    splats = read_splats(splat, max_gaussians)
    capped = len(splats.centers) < splats.total
    notes.append(f"{len(splats.centers)} of {splats.total} Gaussians"
                 + (f" (the {max_gaussians} most opaque × largest; --max-gaussians)" if capped else ""))
    trajs: dict[str, np.ndarray] = {}
    for name, stage, file in (("graph", "graph", "trajectory.parquet"), ("loop", "splat", "trajectory.parquet")):
        m = arts.get(stage)
        if m is None or not m.path(file).is_file():
            notes.append(f"no {name} trajectory ({why_missing(arts, stage) if m is None else f'no {file}'})")
            continue
        trajs[name] = read_trajectory(m.path(file))
    fov_aspect, tag_size = (2.0 * np.arctan(0.5 * 3.0 / 4.0), 4.0 / 3.0), 0.30
    ingest = arts.get("ingest")
    if ingest is not None:
        meta = IngestArtifact(ingest).survey.meta
        cam = meta.camera
        fov_aspect = (2.0 * float(np.arctan(0.5 * cam.height / cam.fy)), cam.width / cam.height)
        tag_size = float(meta.landmark.size_m)
    else:
        notes.append(f"tag size and camera field of view: defaults ({why_missing(arts, 'ingest')})")
    ground = None
    products = arts.get("products")
    if products is not None:
        ground = read_ground(products)
        h, w = ground.rgba.shape[:2]
        notes.append(f"ground layer: orthomosaic {w}×{h} px at z = {ground.z:.3f} m (the DEM's median)")
    else:
        notes.append("no ground layer (the run has no products stage)")
    return ViewerScene(arts.run_id, splats, trajs, fov_aspect, tag_size, ground, notes)


# -- the server --------------------------------------------------------------------------------
def _check_port(host: str, port: int) -> None:
    """ViewerError when ``host:port`` cannot be listened on (viser itself would silently take the
    next free port, or retry forever on a host it cannot bind)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise ViewerError(f"--host {host}: {e.strerror}; give an address of this machine (127.0.0.1, 0.0.0.0)") from e
    fam, _, _, _, addr = infos[0]
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as asyncio's server does
        try:
            s.bind(addr)
        except OSError as e:
            raise ViewerError(f"cannot listen on {host}:{port} ({e.strerror}): the port is in use or not "
                              "allowed; pick another with --port (0: any free port)") from e


def _polyline(T: np.ndarray) -> np.ndarray:
    p = T[:, :3, 3]
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)   # [N-1, 2, 3] segments


def populate(server, scene: ViewerScene) -> dict[str, list]:
    """Add the scene's nodes to a viser server, and a checkbox per layer to the panel; returns
    {layer label: its scene node handles}."""
    from stages.geometry import matrix_to_quat_wxyz

    s = server.scene
    s.set_up_direction("+z")
    layers: dict[str, list] = {}   # the panel's checkbox label -> the scene nodes it shows or hides
    g = scene.splats
    if len(g.centers):
        layers["map"] = [s.add_gaussian_splats(
            "/map", centers=g.centers, covariances=g.covariances, rgbs=g.rgbs, opacities=g.opacities)]
    pts = [T[:, :3, 3] for T in scene.trajectories.values() if len(T)]
    every = np.concatenate(pts) if pts else (g.centers.astype(np.float64) if len(g.centers) else np.zeros((1, 3)))
    lo, hi = np.percentile(every, 2, axis=0), np.percentile(every, 98, axis=0)
    extent = float(max(np.max(hi - lo), 4.0 * scene.tag_size_m))
    for name, T in scene.trajectories.items():
        if len(T) >= 2:
            layers[f"{name} ({'orange' if name == 'graph' else 'cyan'})"] = [s.add_line_segments(
                f"/trajectory/{name}", _polyline(T), COLOURS[name], thickness=3.0, thickness_units="screen")]
    frusta = scene.trajectories.get("loop", scene.trajectories.get("graph"))
    if frusta is not None and len(frusta):
        fov, aspect = scene.fov_aspect
        cams = layers.setdefault("cameras", [])
        for i in np.unique(np.linspace(0, len(frusta) - 1, N_FRUSTUMS).round().astype(int)):
            T = frusta[i]
            cams.append(s.add_camera_frustum(
                f"/cameras/{i}", fov=fov, aspect=aspect, scale=0.04 * extent,
                color=COLOURS["loop" if "loop" in scene.trajectories else "graph"], thickness=2.0,
                thickness_units="screen", wxyz=matrix_to_quat_wxyz(T[:3, :3]), position=T[:3, 3]))
    a = scene.tag_size_m
    layers["tag"] = [s.add_frame("/tag", axes_length=a, axes_radius=a / 40.0)]
    c = np.array([[-a / 2, -a / 2, 0], [a / 2, -a / 2, 0], [a / 2, a / 2, 0], [-a / 2, a / 2, 0]], np.float32)
    s.add_line_segments("/tag/square", np.stack([c, np.roll(c, -1, axis=0)], axis=1), TAG_COLOUR,
                        thickness=3.0, thickness_units="screen")
    if scene.ground is not None:
        x0, y0, x1, y1 = scene.ground.bounds
        # viser's image plane shows row 0 at local -y (its mesh is turned by pi about x); turning
        # the node by pi about x again puts row 0 at +y, the grid's largest y (north-up)
        layers["orthomosaic"] = [s.add_image(
            "/products/orthomosaic", scene.ground.rgba, x1 - x0, y1 - y0, format="png", wxyz=(0.0, 1.0, 0.0, 0.0),
            position=((x0 + x1) / 2, (y0 + y1) / 2, scene.ground.z), cast_shadow=False, receive_shadow=False)]
    # the start view: from the south (-y), above the cameras, onto the middle of the site
    centre = (lo + hi) / 2.0
    centre[2] = float(np.median(g.centers[:, 2])) if len(g.centers) else 0.0
    above = max(0.0, float(hi[2] - centre[2]))
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.position = tuple(centre + np.array([0.0, -1.1 * extent, 0.9 * extent + above]))
    server.gui.add_markdown(f"**ReefMapGS run {scene.run_id}**\n\n" + "\n".join(f"- {n}" for n in scene.notes))
    for label, nodes in layers.items():
        box = server.gui.add_checkbox(label, True)
        box.on_update(lambda ev, nodes=nodes: [setattr(n, "visible", ev.target.value) for n in nodes])
    return layers


def start(scene: ViewerScene, host: str = "127.0.0.1", port: int = 8080):
    """A running viser server showing ``scene`` (``server.get_port()``: the port it listens on)."""
    import viser

    if port != 0:
        _check_port(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if port != 0 and server.get_port() != port:   # taken between the check and the bind
        server.stop()
        raise ViewerError(f"port {port} on {host} is in use: pick another with --port (0: any free port)")
    populate(server, scene)
    return server


def serve(workdir: str | Path, host: str = "127.0.0.1", port: int = 8080, max_gaussians: int = DEFAULT_MAX_GAUSSIANS,
          run_id: str | None = None, on_ready=print) -> None:
    """Load the run, serve it until interrupted (Ctrl+C)."""
    if port != 0:
        _check_port(host, port)   # before the seconds of loading
    scene = load_scene(workdir, run_id, max_gaussians)
    server = start(scene, host, port)
    try:
        for n in scene.notes:
            on_ready(f"  {n}")
        on_ready(f"viewer of run {scene.run_id} at http://{host}:{server.get_port()} (Ctrl+C to stop)")
        while True:
            time.sleep(1.0)
    finally:
        server.stop()
