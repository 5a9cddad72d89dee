"""`vipc inspect`: schema, counts and integrity of shards or HDF5 files, and a contact sheet.

Accepts a shard folder (every ``<split>.json`` manifest and ``.h5`` file in it), a manifest, a
single ``.tar`` shard or an ``.h5`` file. Shards listed in a manifest are checked against its
size and sha256; a lone tar is read through to count its samples. A manifest's fields and shard
names are checked as every reader checks them (:func:`vipcdata.storage.manifest.read_manifest`):
shards outside its folder are a problem unless ``allow_foreign_shards``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from .. import layout
from .codec import decode_sample
from .errors import SampleError, ShardError
from .locations import local_path, shard_location
from .manifest import read_manifest
from .read_config import ReadConfig
from .sample import ObjectSample
from .tar_reader import iter_tar


@dataclass
class Report:
    """What :func:`inspect_path` found: printable lines, problems, and samples to draw."""

    lines: list = field(default_factory=list)
    problems: list = field(default_factory=list)
    samples: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def describe_sample(sample: ObjectSample) -> list[str]:
    """Schema lines of one object sample: field, dtype, shape."""
    lines = [f"  sample {sample.key}: {sample.meta['category']} {sample.synset}/{sample.model}, "
             f"{sample.views} views, listed {sample.meta['listed_views']}"]
    arrays = [("partial", sample.partial), ("gt", sample.gt), ("metadata", sample.metadata),
              ("K", sample.K), ("R", sample.R), ("t", sample.t), ("depth_K", sample.depth_K)]
    for name, arr in arrays:
        if arr is not None:
            lines.append(f"    {name:<13} {str(arr.dtype):<8} {tuple(arr.shape)}")
    fmt = sample.meta.get("image_format", "png")
    img = sample.planes(0)
    channels = "RGBA" if img.shape[0] == 4 else "RGB"
    if sample.raw:  # as stored: RGB(A) planes, bit-packed silhouettes
        lines.append(f"    {'images':<13} {fmt:<8} {tuple(img.shape)} x {sample.views} "
                     f"(uint8 {channels} planes)")
    elif sample.standard:
        lines.append(f"    {'image_VV':<13} {fmt:<8} {img.shape[1:] + img.shape[:1]} x "
                     f"{sample.views} (uint8 {channels}, plain PNGs: the standard layout)")
    else:
        lines.append(f"    {'image_VV':<13} {fmt:<8} {tuple(img.shape)} x {sample.views} "
                     f"(uint8 {channels} planes, each PNG its nonzero box)")
    if sample.silhouettes is not None:
        shape = sample.silhouette_bits(0).shape
        lines.append(f"    {'silhouettes' if sample.raw else 'silhouette_VV':<13} {fmt:<8} "
                     f"{tuple(shape)} x {sample.views} (uint8 packed bits)")
    if sample.has_depth:
        size = sample.meta["depth_size"]
        lines.append(f"    {'depth_VV':<13} {'png':<8} {(size, size)} x {sample.views} "
                     f"(uint16 depth codes, each PNG its nonzero box)")
    lines.append(f"    meta.json     {sorted(sample.meta)}")
    return lines


def _categories(table: dict) -> list[str]:
    return [f"    {syn} {c['name']:<11} {c['samples']:>7} samples {c['pairs']:>9} pairs"
            for syn, c in table.items()]


def _inspect_manifest(path: Path, report: Report, verify: bool, want: int,
                      allow_foreign: bool) -> None:
    m = read_manifest(path, ReadConfig(allow_foreign_shards=allow_foreign))
    report.lines += [f"{path}: split {m['name']}, manifest schema {m['schema_version']}, sample "
                     f"schema {m['sample_schema_version']}",
                     f"  {m['samples']} samples, {m['pairs']} pairs, {len(m['shardlist'])} "
                     f"shards" + (f", HDF5 {m['hdf5']}" if m.get("hdf5") else "")]
    report.lines += _categories(m["categories"])
    bad = 0
    present = []  # shards whose samples may be shown, as files that exist
    for rec in m["shardlist"]:
        url = shard_location(str(path), rec["url"], allow_foreign)
        p = Path(local_path(url)) if local_path(url) is not None else None
        if p is not None and p.is_file():
            present.append(p)
        if p is None:
            report.problems.append(f"{url}: not a local file (vipc inspect checks local shards)")
        elif not p.is_file():
            report.problems.append(f"{p}: missing")
        elif p.stat().st_size != rec["bytes"]:
            report.problems.append(f"{p}: {p.stat().st_size} bytes, manifest says {rec['bytes']}")
        elif verify and layout.sha256_file(p) != rec["sha256"]:
            report.problems.append(f"{p}: sha256 differs from the manifest")
        else:
            continue
        bad += 1
    if m["shardlist"]:
        report.lines.append(f"  shards: {len(m['shardlist']) - bad} ok, {bad} bad"
                            + (" (sha256 verified)" if verify else " (sizes only)"))
    target = len(report.samples) + want
    for k, shard in enumerate(present):
        if k and len(report.samples) >= target:
            break
        _read_tar(shard, report, target - len(report.samples), count=False, describe=k == 0)


def _decode_views(sample: ObjectSample) -> None:
    """Decode every view's image, silhouette and depth map: a sample the contact sheet shows
    is whole (else a SampleError naming its member, reported like the other problems)."""
    for v in range(sample.views):
        sample.plane_crop(v)
        if sample.silhouettes is not None:
            sample.silhouette_bits(v)
        if sample.has_depth:
            sample.depth_codes(v)


def _read_tar(path: Path, report: Report, want: int, count: bool = True,
              describe: bool = True) -> None:
    """Keep ``want`` samples (and describe the first); ``count``: read to the end, report n."""
    n, desc, kept = 0, None, 0
    try:
        with open(path, "rb") as f:
            for raw in iter_tar(f, str(path)):
                n += 1
                if (describe and desc is None) or kept < want:
                    sample = decode_sample(raw, str(path))
                    if describe and desc is None:
                        desc = describe_sample(sample)
                    if kept < want:
                        _decode_views(sample)
                        report.samples.append(sample)
                        kept += 1
                if not count and kept >= want and (desc or not describe):
                    break
    except (ShardError, SampleError) as e:
        report.problems.append(str(e))
    if count:
        report.lines.append(f"{path}: {n} samples")
    report.lines += desc or []


def _inspect_hdf5(path: Path, report: Report, want: int) -> None:
    from .hdf5 import HDF5Objects

    try:
        objs = HDF5Objects(path)
    except SampleError as e:
        report.problems.append(str(e))
        return
    a = objs.attrs
    report.lines += [f"{path}: HDF5 split {a['split']}, schema {a['schema_version']}, "
                     f"{a['samples']} samples, {a['pairs']} pairs"]
    report.lines += _categories(json.loads(a["categories"]))
    if len(objs) != int(a["samples"]):
        report.problems.append(f"{path}: {len(objs)} objects, attributes say {a['samples']}")
    for k in range(min(len(objs), max(want, 1))):
        try:
            sample = objs[k]
            if k == 0:
                report.lines += describe_sample(sample)
            if k < want:
                report.samples.append(sample)
        except SampleError as e:
            report.problems.append(str(e))


def inspect_path(path, samples: int = 4, verify: bool = True,
                 allow_foreign_shards: bool = ReadConfig.allow_foreign_shards) -> Report:
    """Inspect shards / HDF5 at ``path``; see the module docstring."""
    path = Path(path)
    report = Report()
    if path.is_dir():
        # Every *.json is read as a manifest: one that does not parse, or whose schema is not
        # a shard manifest's, is a problem of the folder, not something to pass over.
        targets = sorted(path.glob("*.json")) + sorted(path.glob("*.h5"))
        if not targets:
            raise FileNotFoundError(f"{path}: no shard manifests or HDF5 files")
    else:
        targets = [path]
    for t in targets:
        want = max(0, samples - len(report.samples))
        try:
            if t.suffix == ".json":
                _inspect_manifest(t, report, verify, want, allow_foreign_shards)
            elif t.suffix in (".h5", ".hdf5"):
                _inspect_hdf5(t, report, want)
            elif t.suffix == ".tar":
                _read_tar(t, report, want)
            else:
                report.problems.append(f"{t}: not a manifest, tar shard or HDF5 file")
        except ShardError as e:
            report.problems.append(str(e))
    return report
