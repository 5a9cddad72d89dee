"""Per-view decoding cost of the ways a shard can store an image, on one core.

    python tools/bench/decode.py --shards /tmp/vipc_bench/tree-shards [--views 96] [--repeats 7]

Takes the first views of a PNG shard folder (``vipc shard`` output, schema 4) and times, per
view, what a loader worker does to get the view's RGB(A) planes and silhouette bits:

* ``schema 1 (libpng, BGRA)``: the retired layout, an ordinary S x S BGRA PNG (zlib level 1,
  no filter) decoded by libpng, then reordered into planes (``codec.to_planes``);
* ``planes, libpng``: the schema 4 PNG (cropped planes) decoded by libpng;
* ``planes, zlib (level 1 / 6)``: the same through ``codec.png_rows`` (scanlines straight out of
  zlib), written at zlib level 1 or 6 (the default);
* ``planes, Up filter + cumsum``: rows filtered with PNG's Up filter, undone in numpy;
* ``137 px + resize``: keeping a release image at its 137 px and enlarging it once decoded
  (Pillow's bilinear filter, what ``vipcdata.images.resize_image`` applies), for release-like
  shards (``--source-size 137``);
* silhouettes: the bilevel PNG through libpng then ``np.packbits``, or through ``png_rows``.

Reported: the median over ``--repeats`` passes of the mean time per view, and the bytes.
"""

from __future__ import annotations

import argparse
import statistics
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

from vipcdata.images import resize_image
from vipcdata.storage import codec
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.tar_reader import iter_tar


def _views(shards: Path, count: int):
    manifest = read_manifest(shards / "train.json")
    for entry in manifest["shardlist"]:
        path = shards / entry["url"]
        with open(path, "rb") as f:
            for fields in iter_tar(f, str(path)):
                sample = codec.decode_sample(fields, str(path))
                for v in range(sample.views):
                    yield sample, v
                    count -= 1
                    if count == 0:
                        return


def _time(fn, items, repeats: int) -> float:
    """Median over ``repeats`` passes of the mean ms per item."""
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for item in items:
            fn(item)
        runs.append((time.perf_counter() - start) / len(items) * 1e3)
    return statistics.median(runs)


def _png(image, level: int, flt=cv2.IMWRITE_PNG_FILTER_NONE) -> bytes:
    return cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, level,
                                        cv2.IMWRITE_PNG_FILTER, flt])[1].tobytes()


def _up_rows(data) -> np.ndarray:
    """Scanlines of an Up-filtered greyscale PNG, unfiltered in numpy (every row Up)."""
    view = memoryview(data)
    width = int.from_bytes(view[16:20], "big")
    pos, idat = 33, []
    while pos + 8 <= len(view):
        n = int.from_bytes(view[pos:pos + 4], "big")
        if bytes(view[pos + 4:pos + 8]) == b"IDAT":
            idat.append(view[pos + 8:pos + 8 + n])
        pos += 12 + n
    rows = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(-1, width + 1)
    return np.cumsum(rows[:, 1:], axis=0, dtype=np.uint8)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards", type=Path, required=True)
    ap.add_argument("--views", type=int, default=96)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--source-size", type=int, default=0,
                    help="Also time keeping images at this size and resizing after decoding.")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    views = list(_views(args.shards, args.views))
    planes = [np.ascontiguousarray(s.planes(v)) for s, v in views]
    crops = [np.ascontiguousarray(s.plane_crop(v)[0].reshape(-1, s.plane_crop(v)[0].shape[2]))
             for s, v in views]
    size = planes[0].shape[1]
    bgra = [codec.from_planes(p) for p in planes]
    rows = []

    def row(name, payloads, decode):
        check = decode(payloads[0])
        rows.append((name, statistics.mean(len(p) for p in payloads),
                     _time(decode, payloads, args.repeats)))
        return check

    def libpng(data):
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)

    old = [_png(b, 1) for b in bgra]
    assert np.array_equal(row("schema 1 (libpng, BGRA) + to_planes", old,
                              lambda d: codec.to_planes(libpng(d))), planes[0])
    for level in (1, 6):
        pngs = [_png(c, level) for c in crops]
        assert np.array_equal(row(f"planes, libpng (level {level})", pngs, libpng), crops[0])
        assert np.array_equal(row(f"planes, zlib (level {level})", pngs, codec.png_rows),
                              crops[0])
    up = [_png(c, 6, cv2.IMWRITE_PNG_FILTER_UP) for c in crops]
    assert np.array_equal(row("planes, Up filter + cumsum (level 6)", up, _up_rows), crops[0])
    if args.source_size:
        small = [_png(resize_image(b, args.source_size), 6) for b in bgra]
        row(f"{args.source_size} px BGRA + resize to {size} + to_planes", small,
            lambda d: codec.to_planes(resize_image(libpng(d), size)))
    sils = [s.silhouettes[v] for s, v in views if s.silhouettes is not None]
    if sils:
        row("silhouette, libpng + packbits", sils,
            lambda d: np.packbits(libpng(d) > 127, axis=-1))
        row("silhouette, zlib (packed rows)", sils, codec.png_rows)

    print(f"{len(views)} views of {args.shards}, {size} px, {planes[0].shape[0]} channels, crops "
          f"{np.mean([c.size for c in crops]) / planes[0].size:.0%} of the pixels, one core")
    print("| decoding | bytes per view | ms per view |\n|---|---|---|")
    for name, nbytes, ms in rows:
        print(f"| {name} | {nbytes:,.0f} | {ms:.3f} |")


if __name__ == "__main__":
    main()
