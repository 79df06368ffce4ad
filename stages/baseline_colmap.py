"""baseline.colmap: COLMAP structure-from-motion on the rectified crops (pycolmap), the
alternative a user would pick instead of ReefMapGS (the paper's Table I / III COLMAP rows).

Pure algorithm: given image files, their names and the known pinhole K, run SIFT feature
extraction, matching and incremental mapping (Schönberger & Frahm 2016, "Structure-from-
Motion Revisited"; pycolmap's ``extract_features`` / ``match_*`` / ``incremental_mapping``),
timing each phase, and return the camera poses of the largest model.

Matching without any download (COLMAP's loop detection needs a vocabulary-tree file):
- ``exhaustive``: every pair (small surveys);
- ``sequential``: each frame against the next ``sequential_overlap`` frames (COLMAP's
  sequential matcher, quadratic overlap on), plus loop-closure candidates retrieved by a
  bag of visual words trained on this survey's own SIFT descriptors (Sivic & Zisserman 2003,
  "Video Google": k-means words, tf-idf weights, cosine similarity), given to COLMAP as an
  imported pair list;
- ``auto``: exhaustive up to ``exhaustive_max_frames`` frames, else sequential.

COLMAP's multi-threaded mapper is not bit-reproducible from run to run; the cache holds the
artifact of the first computation under its key (docs/ARCHITECTURE.md "Artifacts, caching and resume").
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from storage.config_base import Section
from storage.errors import StageError

logger = logging.getLogger(__name__)


class BaselineSection(Section):
    """The COLMAP baseline (Table I / III). Off by default: it is slow."""

    colmap: bool = False                       # run the baseline.colmap stage (configs/paper-tables.yaml turns it on)
    matching: Literal["auto", "exhaustive", "sequential"] = "auto"  # pair selection (module docstring)
    exhaustive_max_frames: int = Field(200, ge=2)  # auto: exhaustive up to this many frames, else sequential
    sequential_overlap: int = Field(10, ge=1)  # sequential: match each frame with the next k (COLMAP default 10)
    loop_candidates: int = Field(5, ge=0)      # sequential: retrieved loop-closure pairs per frame (0 = none)
    vocabulary_words: int = Field(256, ge=8)   # visual words of the survey's own vocabulary (k-means)
    max_num_features: int = Field(4096, ge=64)  # SIFT features per image at most (COLMAP default 8192)
    min_num_matches: int = Field(15, ge=4)     # pairs with fewer verified matches are ignored (COLMAP default 15)
    seed: int = 0                              # vocabulary k-means and mapper RNG seed
    threads: int | None = Field(None, ge=1, le=512)  # COLMAP threads; null = all cores (performance only: unkeyed)


@dataclass(frozen=True)
class ColmapResult:
    """What the baseline recovered. Poses in COLMAP's arbitrary, unscaled world frame."""

    names: list[str]                  # [R] frames registered in the largest model
    T_world_cam: np.ndarray           # [R, 4, 4] (cam_from_world inverted)
    frames: int                       # frames given
    models: int                       # reconstructions COLMAP produced
    points3d: int                     # 3D points of the largest model
    mean_reproj_error_px: float       # of the largest model
    pairs: int                        # image pairs matched
    matching: str                     # the mode used (auto resolved)
    timings: dict[str, float] = field(default_factory=dict)  # [s] extract_s, match_s, map_s, total_s
    reconstruction: object = None     # the pycolmap.Reconstruction of the largest model (None if none)


def resolve_matching(cfg: BaselineSection, n_frames: int) -> str:
    if cfg.matching != "auto":
        return cfg.matching
    return "exhaustive" if n_frames <= cfg.exhaustive_max_frames else "sequential"


def sequential_pairs(n: int, overlap: int) -> set[tuple[int, int]]:
    """(i, j), i < j: each frame with the next ``overlap`` frames and, as COLMAP's quadratic
    overlap, the frames 2^k ahead (k < overlap) (colmap/src/colmap/feature/pairing.cc)."""
    out = set()
    for i in range(n):
        for d in range(1, overlap + 1):
            if i + d < n:
                out.add((i, i + d))
        for k in range(overlap):
            d = 2 ** k
            if i + d < n:
                out.add((i, i + d))
    return out


def kmeans(x: np.ndarray, k: int, seed: int, iterations: int = 15) -> np.ndarray:
    """Lloyd's k-means of ``x`` [N, D] float32 -> centres [k, D] (k-means++ seeding, Arthur &
    Vassilvitskii 2007). Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    k = min(k, len(x))
    c = np.empty((k, x.shape[1]), np.float32)
    c[0] = x[rng.integers(len(x))]
    d2 = ((x - c[0]) ** 2).sum(1)
    for j in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1.0 / len(x))
        c[j] = x[rng.choice(len(x), p=p)]
        d2 = np.minimum(d2, ((x - c[j]) ** 2).sum(1))
    for _ in range(iterations):
        a = assign_words(x, c)
        for j in range(k):
            m = a == j
            if m.any():
                c[j] = x[m].mean(0)
    return c


def assign_words(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Nearest centre of each row of ``x`` [N, D] -> [N] int."""
    d = (x ** 2).sum(1)[:, None] - 2 * x @ centres.T + (centres ** 2).sum(1)[None]
    return np.argmin(d, 1)


def retrieval_pairs(descriptors: list[np.ndarray], words: int, per_frame: int, min_gap: int,
                    seed: int, sample: int = 200) -> set[tuple[int, int]]:
    """Loop-closure candidates: for each frame the ``per_frame`` most similar frames at least
    ``min_gap`` frames away, by tf-idf weighted bag-of-words cosine similarity (Sivic &
    Zisserman 2003) over a vocabulary of ``words`` k-means centres trained on up to ``sample``
    descriptors per frame. ``descriptors``: per frame [K_i, 128] (uint8 SIFT)."""
    n = len(descriptors)
    if per_frame == 0 or n < 2:
        return set()
    rng = np.random.default_rng(seed)
    train = [d[rng.permutation(len(d))[:sample]] for d in descriptors if len(d)]
    if not train:
        return set()
    centres = kmeans(np.concatenate(train).astype(np.float32), words, seed)
    hist = np.zeros((n, len(centres)), np.float64)
    for i, d in enumerate(descriptors):
        if len(d):
            np.add.at(hist[i], assign_words(d.astype(np.float32), centres), 1.0)
    tf = hist / np.maximum(hist.sum(1, keepdims=True), 1.0)
    idf = np.log(n / np.maximum((hist > 0).sum(0), 1.0))
    v = tf * idf
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    sim = v @ v.T
    idx = np.arange(n)
    sim[np.abs(idx[:, None] - idx[None]) < min_gap] = -np.inf
    out = set()
    for i in range(n):
        for j in np.argsort(-sim[i], kind="stable")[:per_frame]:
            if np.isfinite(sim[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return out


def _threads(cfg: BaselineSection) -> int:
    return int(cfg.threads) if cfg.threads else -1


def run_colmap(images: list[Path], names: list[str], K: np.ndarray, size: tuple[int, int],
               cfg: BaselineSection, work: Path) -> ColmapResult:
    """SfM of ``images`` (files, in survey order; ``names`` their frame names) with the known
    pinhole ``K`` [3, 3] px of every image (``size`` = width, height), fixed in bundle
    adjustment. ``work`` is a scratch folder (database, image links, models)."""
    import pycolmap

    if len(images) != len(names) or len(images) < 2:
        raise StageError(f"baseline.colmap: needs at least 2 rectified frames, got {len(images)}")
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 1)   # COLMAP's INFO lines (one per block) to warnings only
    try:
        return _run(pycolmap, images, names, K, cfg, work)
    finally:
        pycolmap.logging.minloglevel = level


def _run(pycolmap, images: list[Path], names: list[str], K: np.ndarray, cfg: BaselineSection,
         work: Path) -> ColmapResult:
    work.mkdir(parents=True, exist_ok=True)
    img_dir = work / "images"
    img_dir.mkdir(exist_ok=True)
    # COLMAP reads images from one folder: link each crop under a unique name (position + frame name)
    files = [f"{i:06d}.png" for i in range(len(images))]
    for f, src in zip(files, images):
        (img_dir / f).symlink_to(Path(src).resolve())
    by_file = dict(zip(files, names))
    db = work / "database.db"
    t: dict[str, float] = {}
    t0 = time.perf_counter()

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = _threads(cfg)
    ext.sift.max_num_features = cfg.max_num_features
    pycolmap.extract_features(db, img_dir, image_names=files, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
    t["extract_s"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    mode = resolve_matching(cfg, len(files))
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = _threads(cfg)
    database = pycolmap.Database.open(str(db))
    try:
        id_of = {im.name: im.image_id for im in database.read_all_images()}
        if mode == "exhaustive":
            pairs = {(i, j) for i in range(len(files)) for j in range(i + 1, len(files))}
        else:
            desc = [np.asarray(database.read_descriptors(id_of[f]).data, np.uint8) for f in files]
            pairs = sequential_pairs(len(files), cfg.sequential_overlap) | retrieval_pairs(
                desc, cfg.vocabulary_words, cfg.loop_candidates, cfg.sequential_overlap + 1, cfg.seed)
    finally:
        database.close()
    pair_file = work / "pairs.txt"
    pair_file.write_text("".join(f"{files[i]} {files[j]}\n" for i, j in sorted(pairs)))
    popt = pycolmap.ImportedPairingOptions()
    popt.match_list_path = str(pair_file)
    pycolmap.match_image_pairs(db, matching_options=mopt, pairing_options=popt, device=pycolmap.Device.cpu)
    t["match_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    opt = pycolmap.IncrementalPipelineOptions()
    opt.num_threads = _threads(cfg)
    opt.random_seed = cfg.seed
    opt.min_num_matches = cfg.min_num_matches
    opt.ba_refine_focal_length = False        # the intrinsics are known (rectified pinhole)
    opt.ba_refine_principal_point = False
    opt.ba_refine_extra_params = False
    opt.mapper.abs_pose_refine_focal_length = False
    opt.mapper.abs_pose_refine_extra_params = False
    (work / "sparse").mkdir(exist_ok=True)
    models = pycolmap.incremental_mapping(db, img_dir, work / "sparse", options=opt)
    t["map_s"] = time.perf_counter() - t2
    t["total_s"] = time.perf_counter() - t0
    t = {k: round(v, 3) for k, v in t.items()}
    logger.info("baseline.colmap: %d frames, %s matching (%d pairs), %d model(s); extract %.1f s, match %.1f s, "
                "map %.1f s", len(files), mode, len(pairs), len(models), t["extract_s"], t["match_s"], t["map_s"])
    if not models:
        return ColmapResult([], np.zeros((0, 4, 4)), len(files), 0, 0, float("nan"), len(pairs), mode, t, None)
    rec = max(models.values(), key=lambda r: (r.num_reg_images(), -min(r.reg_image_ids(), default=0)))
    regs = sorted(rec.images.values(), key=lambda im: im.name)
    regs = [im for im in regs if im.has_pose]
    T = np.stack([_T_world_cam(im) for im in regs]) if regs else np.zeros((0, 4, 4))
    return ColmapResult([by_file[im.name] for im in regs], T, len(files), len(models), rec.num_points3D(),
                        float(rec.compute_mean_reprojection_error()), len(pairs), mode, t, rec)


def _T_world_cam(image) -> np.ndarray:
    """pycolmap's cam_from_world (Rigid3d) -> T_world_cam [4, 4] (docs/ARCHITECTURE.md "Conventions")."""
    M = np.eye(4)
    M[:3, :4] = np.asarray(image.cam_from_world().matrix(), float)
    return np.linalg.inv(M)
