"""A sample's payloads: ``.npy`` arrays (no pickles) and the PNGs of images, silhouettes and
depth codes, written and read.

Images are (3|4, S, S) uint8 RGB(A) planes inside the package and (S, S, 3|4) BGR(A) for cv2
(:func:`to_planes`, :func:`from_planes`). A payload that cannot be decoded is a
:class:`vipcdata.storage.errors.SampleError` naming it (``what``).
"""

from __future__ import annotations

import functools
import io
import math
import zlib

import cv2
import numpy as np

from .errors import SampleError

# Decoding is the loaders' largest cost. A view's image is stored as its RGB(A) planes, cropped
# to the box outside which every value is 0, as one greyscale PNG (C h, w): decoding yields the
# batch's plane layout with no pixel shuffle, and inflates only the object's box, not the empty
# background around it. Unfiltered rows let :func:`png_rows` read the scanlines straight out of
# zlib (libpng's per-row work and copies skipped; row filters cost more to undo than they
# save); zlib level 6 inflates faster than level 1 (fewer literals) at more encoding time
# (docs/BENCHMARKS.md). Bilevel silhouettes come out of it as the transport's packed bits.
PNG_IMAGE = [cv2.IMWRITE_PNG_COMPRESSION, 6, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
PNG_MASK = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
            cv2.IMWRITE_PNG_BILEVEL, 1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def npy_bytes(arr: np.ndarray) -> bytes:
    """Deterministic ``.npy`` bytes (no pickles)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def npy_array(data) -> np.ndarray:
    """Parse ``.npy`` bytes (or a memoryview) without a copy (read-only view into ``data``)."""
    head = bytes(data[:12])
    hlen = int.from_bytes(head[8:10], "little") + 10 if head[6:7] == b"\x01" else \
        int.from_bytes(head[8:12], "little") + 12
    shape, fortran, dtype = _npy_header(bytes(data[:hlen]))
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=hlen)
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


@functools.lru_cache(maxsize=4096)
def _npy_header(header: bytes):
    """(shape, fortran, dtype) of a ``.npy`` header. Cached: numpy parses it with
    ``ast.literal_eval``, slow next to reading the array, and a shard's headers repeat from
    sample to sample."""
    buf = io.BytesIO(header)
    version = np.lib.format.read_magic(buf)
    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                   else np.lib.format.read_array_header_2_0)
    shape, fortran, dtype = read_header(buf)
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed")
    if buf.tell() != len(header):
        raise ValueError("malformed .npy header")
    return shape, fortran, dtype


def png_bytes(image: np.ndarray, mask: bool = False) -> bytes:
    """PNG of an (H, W) or (H, W, 3|4) uint8 array in cv2 channel order (BGR / BGRA); ``mask``:
    a bilevel PNG of a 0/255 array."""
    ok, buf = cv2.imencode(".png", image, PNG_MASK if mask else PNG_IMAGE)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def png_rows(data) -> np.ndarray | None:
    """The scanlines of a greyscale, non-interlaced PNG whose rows are all unfiltered (how
    :func:`png_bytes` writes), straight out of zlib: (H, W) uint8 for 8-bit, (H, W) uint16 for
    16-bit, (H, ceil(W / 8)) ``np.packbits`` rows for 1-bit. None for any other PNG (decode it
    with cv2 instead).

    Raises:
        zlib.error: corrupt compressed data (zlib's checksum), ValueError: truncated chunks.
    """
    view = memoryview(data)
    if bytes(view[:8]) != PNG_SIGNATURE or bytes(view[12:16]) != b"IHDR":
        return None
    width, height = int.from_bytes(view[16:20], "big"), int.from_bytes(view[20:24], "big")
    depth, colour, interlace = view[24], view[25], view[28]
    if colour != 0 or depth not in (1, 8, 16) or interlace:
        return None
    pos, idat = 33, []
    while pos + 8 <= len(view):
        n = int.from_bytes(view[pos:pos + 4], "big")
        kind = bytes(view[pos + 4:pos + 8])
        if pos + 12 + n > len(view):
            raise ValueError("truncated PNG chunk")
        if kind == b"IDAT":
            idat.append(view[pos + 8:pos + 8 + n])
        elif kind == b"IEND":
            break
        pos += 12 + n
    stride = (width * depth + 7) // 8 + 1  # a filter-type byte, then the row
    inflate, want, parts, got = zlib.decompressobj(), height * stride, [], 0
    for chunk in idat:  # never more than the header's size plus one byte (a zlib bomb stops)
        parts.append(inflate.decompress(chunk, want + 1 - got))
        got += len(parts[-1])
        if got > want:  # (a max_length of 0 would mean no limit)
            break
    raw = parts[0] if len(parts) == 1 else b"".join(parts)  # one chunk: no copy
    if not inflate.eof or len(raw) != want:
        raise ValueError("PNG image data is truncated or has the wrong size")
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride)
    if rows[:, 0].any():
        return None
    return rows[:, 1:].view(">u2").astype(np.uint16) if depth == 16 else rows[:, 1:]


def nonzero_box(planes: np.ndarray) -> tuple[int, int, int, int]:
    """(y0, x0, h, w) of the smallest box of (C, S, S) planes outside which every value is 0
    (at least 1 x 1, so an empty image still has a PNG)."""
    rows = np.flatnonzero(planes.any(axis=(0, 2)))
    cols = np.flatnonzero(planes.any(axis=(0, 1)))
    if not len(rows):
        return 0, 0, 1, 1
    return int(rows[0]), int(cols[0]), int(rows[-1] - rows[0] + 1), int(cols[-1] - cols[0] + 1)


def plane_png(planes: np.ndarray) -> tuple[bytes, list[int]]:
    """(C, S, S) uint8 planes -> (PNG of the nonzero box's planes stacked, (C h, w); the box
    [y0, x0, h, w])."""
    y0, x0, h, w = nonzero_box(planes)
    crop = planes[:, y0:y0 + h, x0:x0 + w].reshape(-1, w)
    return png_bytes(np.ascontiguousarray(crop)), [y0, x0, h, w]


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return len(data).to_bytes(4, "big") + kind + data + \
        zlib.crc32(kind + data).to_bytes(4, "big")


def depth_png(code: np.ndarray) -> tuple[bytes, list[int]]:
    """(D, D) uint16 depth codes -> (16-bit greyscale PNG of their nonzero box, the box [y0, x0,
    h, w]): unfiltered rows in one IDAT chunk, deflated at level 0 (stored blocks).

    zlib would shrink the codes, but their low bytes are noise, so inflating them is Huffman
    decoding of every byte, a large share of the loader's time per pair for the sensor, whatever
    the level or PNG filter (docs/BENCHMARKS.md).
    Stored blocks in one chunk read as one copy (cv2 writes 8 KB chunks)."""
    y0, x0, h, w = nonzero_box(code[None])
    crop = code[y0:y0 + h, x0:x0 + w].astype(">u2")
    rows = np.zeros((h, 1 + 2 * w), np.uint8)  # filter byte 0 (none), then the row
    rows[:, 1:] = crop.view(np.uint8).reshape(h, 2 * w)
    header = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([16, 0, 0, 0, 0])
    data = (PNG_SIGNATURE + _png_chunk(b"IHDR", header)
            + _png_chunk(b"IDAT", zlib.compress(rows.tobytes(), 0)) + _png_chunk(b"IEND", b""))
    return data, [y0, x0, h, w]


def to_planes(image: np.ndarray) -> np.ndarray:
    """(S, S, 3|4) uint8 BGR(A) (cv2 order) -> new (3|4, S, S) RGB(A) planes."""
    c = image.shape[2]
    out = np.empty((c,) + image.shape[:2], np.uint8)
    pairs = [2, 0, 1, 1, 0, 2, 3, 3][:2 * c]  # (source channel, plane) pairs
    cv2.mixChannels([np.ascontiguousarray(image)], list(out), pairs)  # faster than numpy's copy
    return out


def from_planes(planes: np.ndarray) -> np.ndarray:
    """(3|4, S, S) uint8 RGB(A) planes -> new (S, S, 3|4) BGR(A) (cv2 order)."""
    order = [2, 1, 0, 3][:planes.shape[0]]
    return np.ascontiguousarray(planes[order].transpose(1, 2, 0))


def decode_png(data, what: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SampleError(f"{what}: undecodable PNG")
    return img


def check_png_header(data, what: str, shape: tuple[int, int]) -> None:
    """Refuse a payload that is not a greyscale PNG of ``shape`` (H, W) pixels by its header,
    before anything is decoded (a header may claim any size: decoding then holds at most
    2 H W bytes)."""
    view = memoryview(data)
    if len(view) < 33 or bytes(view[:8]) != PNG_SIGNATURE or bytes(view[12:16]) != b"IHDR":
        raise SampleError(f"{what}: not a PNG")
    got = int.from_bytes(view[20:24], "big"), int.from_bytes(view[16:20], "big")
    if got != tuple(shape):
        raise SampleError(f"{what}: PNG header says {got[0]} x {got[1]} px (H x W), "
                          f"meta.json needs {shape[0]} x {shape[1]}")
    if view[25] != 0 or view[24] not in (1, 8, 16):  # what png_bytes writes: one grey channel
        raise SampleError(f"{what}: PNG header says colour type {view[25]}, bit depth "
                          f"{view[24]}; the sample's PNGs are greyscale of 1, 8 or 16 bits")


def png_pixels(data, what: str, bilevel: bool, shape: tuple[int, int]) -> np.ndarray:
    """A greyscale PNG's pixels: (H, W) uint8, or for ``bilevel`` its (H, ceil(W / 8)) packed
    rows; through :func:`png_rows` when the PNG allows, else cv2. ``shape``: the (H, W) the
    header must give."""
    check_png_header(data, what, shape)
    try:
        rows = png_rows(data)
    except (ValueError, zlib.error) as e:
        raise SampleError(f"{what}: corrupt PNG ({e})") from None
    depth = memoryview(data)[24] if rows is not None else None
    if rows is not None and depth == (1 if bilevel else 8):
        return rows
    img = decode_png(data, what)
    if img.ndim != 2:
        raise SampleError(f"{what}: a {img.shape[2]}-channel PNG where greyscale is expected")
    return np.packbits(img > 127, axis=-1) if bilevel else img
