"""Clouds a user hands to or gets from ``xmfnet complete``: reading partials from ``.npy``,
``.pcd`` and any trimesh-readable cloud or mesh, and writing completions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# What a completion is written as (trimesh exporters that keep a bare point set).
CLOUD_SUFFIXES = (".ply", ".xyz", ".obj")


class CloudError(ValueError):
    """A file that holds no usable cloud; the message names the file and why."""


def read_cloud(path: Path) -> np.ndarray:
    """(N, 3) float32 points of a ``.npy`` (N x 3 array), ``.pcd`` (ASCII or uncompressed
    binary) or a cloud / mesh trimesh reads (its vertices: ``.ply``, ``.obj``, ...).

    Raises:
        CloudError: the file is unreadable, not N x 3, empty, or has NaN / infinite
            coordinates (a mesh file is diagnosed first, so a broken PLY says why).
    """
    from vipcdata.generation.meshes import MESH_SUFFIXES, diagnose_mesh_file

    path = Path(path)
    suffix = path.suffix.lower()
    reason = diagnose_mesh_file(path) if suffix in MESH_SUFFIXES else None
    if reason is not None:
        raise CloudError(f"{path}: {reason}")
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".pcd":
            pts = read_pcd(path)
        else:
            import trimesh

            geom = trimesh.load(str(path), process=False)
            pts = np.asarray(geom.vertices if hasattr(geom, "vertices") else geom.dump(
                concatenate=True).vertices)
    except Exception as e:
        raise CloudError(f"{path}: unreadable ({type(e).__name__}: {e})") from None
    pts = np.asarray(pts, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise CloudError(f"{path}: expected N x 3 points, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise CloudError(f"{path}: NaN or infinite coordinates")
    return pts


def read_pcd(path: Path) -> np.ndarray:
    """(N, 3) x, y, z of an ASCII or uncompressed binary PCD file (other fields ignored)."""
    raw = Path(path).read_bytes()
    header = {}
    offset = 0
    for line in raw.split(b"\n"):
        offset += len(line) + 1
        words = line.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    points = int(header["POINTS"][0])
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        table = np.loadtxt(raw[offset:].decode().splitlines(), ndmin=2)
        cols = np.cumsum([0] + counts)
        return np.stack([table[:, cols[fields.index(a)]] for a in "xyz"], axis=1)
    if kind != "binary":
        raise ValueError(f"PCD DATA {kind} is not supported (ascii or binary)")
    dtype = np.dtype([(f, f"{ {'F': 'f', 'I': 'i', 'U': 'u'}[t]}{s}", (c,))
                      for f, s, t, c in zip(fields, sizes, types, counts)])
    rec = np.frombuffer(raw, dtype=dtype, count=points, offset=offset)
    return np.stack([rec[a][:, 0] for a in "xyz"], axis=1)


def write_cloud(path: Path, points: np.ndarray) -> None:
    """(N, 3) points to ``path`` as one of ``CLOUD_SUFFIXES`` (the suffix picks the format),
    making its folder."""
    import trimesh

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.PointCloud(points).export(path)
