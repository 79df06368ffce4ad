"""File formats of the artifact store: Parquet tables, EXR (float depth, half linear
RGB), PNG, JSON, PLY. Conventions are converted here and nowhere else (docs/ARCHITECTURE.md "Conventions", rule 3).

A writer that fails for lack of space raises storage.errors.DiskFullError naming the path, the
bytes it was writing and the bytes free (storage.diskspace); any other failure is raised as it was.
"""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from storage import diskspace
from storage.errors import DiskFullError, StoreError


@contextmanager
def _writing(path: str | os.PathLike, nbytes: int | None) -> Iterator[None]:
    """Turn a failure for lack of space while writing ``nbytes`` to ``path`` into DiskFullError
    (the half-written file removed first, so that the bytes free it names are those it had)."""
    try:
        yield
    except DiskFullError:
        raise
    except Exception as e:
        if diskspace.is_no_space(e):
            _discard(path)
            raise diskspace.disk_full(path, nbytes, cause=e) from e
        raise


def _discard(path: str | os.PathLike) -> None:
    """Remove a half-written file (it would be overwritten anyway; nothing reads it)."""
    try:
        os.unlink(path)
    except OSError:
        pass


# -- tables -------------------------------------------------------------------
def write_table(path: str | os.PathLike, df) -> Path:
    """Write a pandas DataFrame as Parquet (zstd)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    with _writing(path, table.nbytes):
        pq.write_table(table, str(path), compression="zstd")
    return Path(path)


def read_table(path: str | os.PathLike):
    import pyarrow.parquet as pq

    try:
        return pq.read_table(str(path)).to_pandas()
    except (OSError, ValueError) as e:
        raise StoreError(f"cannot read Parquet table {path}: {e}") from e


# -- trajectory CSV (reference/, truth/) ----------------------------------------
TRAJECTORY_COLUMNS = ("stamp_s", "x", "y", "z", "qw", "qx", "qy", "qz")


def read_trajectory_csv(path: str | os.PathLike):
    """reference/trajectory.csv or truth/trajectory.csv (docs/ARCHITECTURE.md "Survey folder") ->
    DataFrame with float64 ``stamp_s, x, y, z, qw, qx, qy, qz`` (T_world_cam, quaternion
    w x y z) and, when the file has one, a str ``image`` column (file name of the frame).
    Header names may carry spaces (``stamp_s, x, …`` as Metashape writes them)."""
    import pandas as pd

    try:
        df = pd.read_csv(path, skipinitialspace=True)
    except (OSError, ValueError, pd.errors.ParserError) as e:
        raise StoreError(f"cannot read trajectory {path}: {e}") from e
    df.columns = [str(c).strip() for c in df.columns]
    missing = [c for c in TRAJECTORY_COLUMNS if c not in df.columns]
    if missing:
        raise StoreError(f"trajectory {path}: missing column(s) {missing} (has {list(df.columns)}; "
                         f"needs {list(TRAJECTORY_COLUMNS)}, optional 'image')")
    out = pd.DataFrame({c: pd.to_numeric(df[c], errors="coerce").astype(np.float64) for c in TRAJECTORY_COLUMNS})
    bad = np.flatnonzero(out.isna().any(axis=1).to_numpy())
    if len(bad):
        lines = ", ".join(str(i + 2) for i in bad[:5]) + (" …" if len(bad) > 5 else "")
        raise StoreError(f"trajectory {path}: empty or non-numeric values at line(s) {lines}; fix or delete those rows")
    if "image" in df.columns:
        out["image"] = df["image"].fillna("").astype(str).str.strip()  # "" = match by stamp
    return out


# -- JSON ---------------------------------------------------------------------
def write_json(path: str | os.PathLike, obj: Any) -> Path:
    text = json.dumps(obj, indent=1, sort_keys=True, default=_np_default) + "\n"
    with _writing(path, len(text.encode())), open(path, "w") as f:
        f.write(text)
    return Path(path)


def read_json(path: str | os.PathLike) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise StoreError(f"cannot read JSON {path}: {e}") from e


def _np_default(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# -- EXR ----------------------------------------------------------------------
def write_exr_depth(path: str | os.PathLike, depth_m: np.ndarray) -> Path:
    """depth_m: [H, W] float32 metres (0 or NaN = invalid), channel 'Z'."""
    import OpenEXR

    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise StoreError(f"depth map for {path} must be [H, W], got shape {d.shape}")
    with _writing(path, d.nbytes):
        OpenEXR.File(_exr_header(), {"Z": d}).write(str(path))
    return Path(path)


def write_exr_rgb(path: str | os.PathLike, rgb_linear: np.ndarray) -> Path:
    """rgb_linear: [H, W, 3] linear RGB, stored as half floats."""
    import OpenEXR

    a = np.ascontiguousarray(rgb_linear, dtype=np.float16)
    if a.ndim != 3 or a.shape[2] != 3:
        raise StoreError(f"RGB image for {path} must be [H, W, 3], got shape {a.shape}")
    with _writing(path, a.nbytes):
        OpenEXR.File(_exr_header(), {"RGB": a}).write(str(path))
    return Path(path)


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """[H, W] for a depth file ('Z'), [H, W, 3] for RGB."""
    import OpenEXR

    try:
        ch = OpenEXR.File(str(path)).channels()
    except Exception as e:  # OpenEXR raises plain RuntimeError/Exception
        raise StoreError(f"cannot read EXR {path}: {e}") from e
    for name in ("Z", "RGB", "Y"):
        if name in ch:
            return np.asarray(ch[name].pixels)
    raise StoreError(f"EXR {path} has channels {sorted(ch)}; expected Z or RGB")


def _exr_header():
    import OpenEXR

    return {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}


# -- PNG ----------------------------------------------------------------------
def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """rgb: [H, W, 3] uint8/uint16 RGB (or [H, W] grey)."""
    import cv2

    a = np.asarray(rgb)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    with _writing(path, a.nbytes):
        ok = cv2.imwrite(str(path), a)
    if not ok:   # imwrite says no more than that; a file system short of its size is why, most likely
        if Path(path).parent.is_dir() and diskspace.looks_full(path, a.nbytes):
            _discard(path)
            raise diskspace.disk_full(path, a.nbytes)
        raise StoreError(f"cannot write PNG {path} (OpenCV's imwrite failed; "
                         f"{diskspace.fmt_bytes(diskspace.free_bytes(path))} free there)")
    return Path(path)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """[H, W, 3] RGB in the file's bit depth."""
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if a is None:
        raise StoreError(f"cannot read image {path}: missing, empty or not an image")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGRA2RGB if a.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return a


# -- PLY ----------------------------------------------------------------------
def write_ply(path: str | os.PathLike, fields: dict[str, np.ndarray]) -> Path:
    """A vertex-only binary PLY with one float32 property per key ([N] arrays)."""
    from plyfile import PlyData, PlyElement

    n = {len(v) for v in fields.values()}
    if len(n) != 1:
        raise StoreError(f"PLY fields for {path} have different lengths: { {k: len(v) for k, v in fields.items()} }")
    arr = np.empty(n.pop(), dtype=[(k, "f4") for k in fields])
    for k, v in fields.items():
        arr[k] = v
    with _writing(path, arr.nbytes):
        PlyData([PlyElement.describe(arr, "vertex")]).write(str(path))
    return Path(path)


def read_ply(path: str | os.PathLike) -> dict[str, np.ndarray]:
    from plyfile import PlyData

    try:
        v = PlyData.read(str(path))["vertex"].data
    except Exception as e:
        raise StoreError(f"cannot read PLY {path}: {e}") from e
    return {k: np.asarray(v[k]) for k in v.dtype.names}
