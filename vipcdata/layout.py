"""The ShapeNet-ViPC tree: paths, `.dat` pickles (safe reading), list files, metadata files.

Layout under a dataset root (docs/FORMAT.md has dtypes, shapes and frames)::

    ShapeNetViPC-Partial/<synset>/<model>/<VV>.dat          partial seen from view VV
    ShapeNetViPC-GT/<synset>/<model>/<VV>.dat               complete cloud in view VV's frame
    ShapeNetViPC-View/<synset>/<model>/rendering/<VV>.png   + rendering_metadata.txt, renderings.txt
    train_list.txt, test_list.txt                           one ``synset;model;VV`` per line

Extras written by ``vipc generate`` that the reference loaders ignore are listed in
:data:`EXTRA_FILES`.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PARTIAL_DIR = "ShapeNetViPC-Partial"
GT_DIR = "ShapeNetViPC-GT"
VIEW_DIR = "ShapeNetViPC-View"
TREES = (PARTIAL_DIR, GT_DIR, VIEW_DIR)
TRAIN_LIST = "train_list.txt"
TEST_LIST = "test_list.txt"
# The public release's own split (80/20 over (object, view) pairs), used by its benchmarks.
RELEASE_TRAIN_LIST = "train_list2.txt"
RELEASE_TEST_LIST = "test_list2.txt"

EXTRA_FILES = {
    "cameras": "cameras.json",            # in ShapeNetViPC-View/<syn>/<model>/
    "silhouette": "silhouette/{view}.png",
    "depth": "depth/{view}.png",
    "complete": "complete.npy",           # in ShapeNetViPC-GT/<syn>/<model>/, canonical frame
    "partials": "partials.npy",           # in ShapeNetViPC-Partial/<syn>/<model>/, canonical frame
}

# The ViPC synsets and the names used on the command line.
SYNSETS = {
    "airplane": "02691156", "cabinet": "02933112", "car": "02958343", "chair": "03001627",
    "lamp": "03636649", "sofa": "04256520", "table": "04379243", "watercraft": "04530566",
    "bench": "02828884", "monitor": "03211117", "speaker": "03691459", "firearm": "04090263",
    "cellphone": "04401088",
}
CATEGORY_NAMES = {v: k for k, v in SYNSETS.items()}
# Other names of the same categories (the reference code says plane and couch).
CATEGORY_ALIASES = {"plane": "airplane", "couch": "sofa"}


def category_label(synset: str) -> str:
    """``"airplane (02691156)"`` for a ViPC synset, the folder name itself for a custom category."""
    return f"{CATEGORY_NAMES[synset]} ({synset})" if synset in CATEGORY_NAMES else synset


def missing_categories(wanted, present, where: str) -> None:
    """Raise ValueError naming the ``wanted`` category ids not in ``present`` and listing what
    ``where`` holds; nothing when all are there."""
    missing = sorted(set(wanted) - set(present))
    if missing:
        raise ValueError(f"{where}: no objects of {', '.join(category_label(c) for c in missing)}; it holds "
                         f"{', '.join(category_label(c) for c in sorted(present)) or 'none'}")


def category_id(name: str) -> str:
    """The one vocabulary of categories, everywhere a category is named (generate, shard, loaders,
    train, eval): one of the 13 ViPC names or an alias, in any case, -> its synset id; a synset id
    as is; any other name -> itself in lower case, which is the folder ``vipc generate`` writes
    for it. Raises ValueError for names that cannot be a folder name."""
    clean = name.strip()
    low = clean.lower()
    low = CATEGORY_ALIASES.get(low, low)
    if low in SYNSETS:
        return SYNSETS[low]
    if not clean or clean in (".", "..") or any(c in clean for c in "/\\\0"):
        raise ValueError(f"category {name!r} cannot name a folder")
    return low
BENCHMARK_CATEGORIES = ("airplane", "cabinet", "car", "chair", "lamp", "sofa", "table",
                        "watercraft")


def view_name(view: int) -> str:
    return f"{view:02d}"


@dataclass(frozen=True, order=True)
class ObjectKey:
    """One object of a tree: its synset (category folder) and model name."""

    synset: str
    model: str

    def dir(self, root: Path, tree: str) -> Path:
        return Path(root) / tree / self.synset / self.model


def partial_path(root, key: ObjectKey, view: int) -> Path:
    return key.dir(root, PARTIAL_DIR) / f"{view_name(view)}.dat"


def gt_path(root, key: ObjectKey, view: int) -> Path:
    return key.dir(root, GT_DIR) / f"{view_name(view)}.dat"


def rendering_dir(root, key: ObjectKey) -> Path:
    return key.dir(root, VIEW_DIR) / "rendering"


def image_path(root, key: ObjectKey, view: int) -> Path:
    return rendering_dir(root, key) / f"{view_name(view)}.png"


class UnsafePickleError(ValueError):
    """A `.dat` file asked the unpickler for something other than a numpy array."""


_ALLOWED_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    # Protocol-2 pickles store bytes as _codecs.encode(str, "latin1"): a pure conversion.
    ("_codecs", "encode"),
}


class _ArrayOnlyUnpickler(pickle.Unpickler):
    """Admits the globals a pickled numpy array needs and refuses every other one."""

    def find_class(self, module, name):
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"refused to load global {module}.{name}")

    def persistent_load(self, pid):
        raise UnsafePickleError("refused a persistent id")


def read_dat(path) -> np.ndarray:
    """Read a ShapeNet-ViPC `.dat` cloud without executing anything it might contain.

    Returns:
        (N, 3) float32 array.
    Raises:
        UnsafePickleError: the file references anything but numpy array construction.
        ValueError: the file is not a finite (N, 3) float array (message names the file).
    """
    path = Path(path)
    data = path.read_bytes()
    try:
        arr = _ArrayOnlyUnpickler(io.BytesIO(data), encoding="latin1").load()
    except UnsafePickleError as e:
        raise UnsafePickleError(f"{path}: {e}; not a plain numpy array pickle") from None
    except Exception as e:  # truncated or corrupt pickle
        raise ValueError(f"{path}: unreadable pickle ({type(e).__name__}: {e})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu" or arr.ndim != 2 \
            or arr.shape[1] != 3:
        desc = f"{type(arr).__name__} {getattr(arr, 'dtype', '')} {getattr(arr, 'shape', '')}"
        raise ValueError(f"{path}: expected an (N, 3) float array, got {desc}")
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: contains NaN or infinite coordinates")
    return arr


# numpy >= 2 pickles its arrays as numpy._core.multiarray._reconstruct, a module numpy < 1.26
# lacks (the reference code pins 1.22); numpy.core.multiarray resolves under 1.x and 2.x alike.
_NEW_RECONSTRUCT = b"cnumpy._core.multiarray\n_reconstruct\n"
_OLD_RECONSTRUCT = b"cnumpy.core.multiarray\n_reconstruct\n"


def dat_bytes(points: np.ndarray) -> bytes:
    """Pickle an (N, 3) float32 cloud the way the public release stores it (protocol 2), naming
    ``numpy.core.multiarray`` so that numpy 1.x and 2.x both load it."""
    data = pickle.dumps(np.ascontiguousarray(points, dtype=np.float32), protocol=2)
    # Protocol 2 writes the reconstructor as the first GLOBAL opcode, right after the PROTO header:
    # a newline-terminated text field, so the module name can be swapped in place.
    if data[2:2 + len(_NEW_RECONSTRUCT)] == _NEW_RECONSTRUCT:
        data = data[:2] + _OLD_RECONSTRUCT + data[2 + len(_NEW_RECONSTRUCT):]
    return data


def repair_dat(path) -> bool:
    """Rewrite one `.dat` pickle that names ``numpy._core`` (written under numpy >= 2, unreadable
    by numpy < 1.26) so that it names ``numpy.core``; atomic (a temporary file, then a rename).
    Only that name changes: the array bytes stay as they are.

    Returns:
        True when the file was rewritten, False when it needed nothing.
    """
    path = Path(path)
    data = path.read_bytes()
    if data[2:2 + len(_NEW_RECONSTRUCT)] != _NEW_RECONSTRUCT:
        return False
    tmp = path.with_name(f".{path.name}.repair{os.getpid()}")
    try:
        tmp.write_bytes(data[:2] + _OLD_RECONSTRUCT + data[2 + len(_NEW_RECONSTRUCT):])
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return True


def parse_list_line(line: str) -> tuple[ObjectKey, int] | None:
    """Parse ``synset;model;VV`` or ``synset/model/VV``; None for a blank line."""
    line = line.strip()
    if not line:
        return None
    parts = line.split(";") if ";" in line else line.split("/")
    if len(parts) != 3:
        raise ValueError(f"expected synset;model;view, got {line!r}")
    syn, model, view = (p.strip() for p in parts)
    view = view.removesuffix(".dat").removesuffix(".png")
    if not view.isdigit():
        raise ValueError(f"view must be a number, got {line!r}")
    return ObjectKey(syn, model), int(view)


def read_list(path) -> list[tuple[ObjectKey, int]]:
    """Read a list file (either separator, final newline optional)."""
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        try:
            item = parse_list_line(line)
        except ValueError as e:
            raise ValueError(f"{path}:{n}: {e}") from None
        if item is not None:
            out.append(item)
    return out


def list_text(items) -> str:
    """List file text for (ObjectKey, view) pairs, ``;``-separated, one per line."""
    return "".join(f"{k.synset};{k.model};{view_name(v)}\n" for k, v in items)


def read_rendering_metadata(path) -> list[tuple[float, ...]]:
    """(V, 5) rows of ``rendering_metadata.txt``: az, el, inplane, distance ratio, fov."""
    from .cameras import parse_metadata_line

    rows = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(parse_metadata_line(line))
            except ValueError as e:
                raise ValueError(f"{path}:{n}: {e}") from None
    return rows


def sha256_file(path, chunk: int = 1 << 22) -> str:
    """The sha256 hex digest of a local file, read ``chunk`` bytes at a time."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while data := f.read(chunk):
            h.update(data)
    return h.hexdigest()


def atomic_write_bytes(path, data: bytes) -> None:
    """Write to a temporary sibling then rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def split_objects(keys: list[ObjectKey], fraction: float, seed: int):
    """Seeded split by object, stratified per synset: (train keys, test keys).

    Each synset with two or more objects gets at least one object on each side."""
    train, test = [], []
    by_syn: dict[str, list[ObjectKey]] = {}
    for k in sorted(keys):
        by_syn.setdefault(k.synset, []).append(k)
    for syn, ks in sorted(by_syn.items()):
        order = np.random.default_rng(
            int.from_bytes(hashlib.sha256(f"split/{seed}/{syn}".encode()).digest()[:8],
                           "little")).permutation(len(ks))
        n_train = int(round(fraction * len(ks)))
        if len(ks) >= 2 and 0 < fraction < 1:  # both sides non-empty where possible
            n_train = min(max(n_train, 1), len(ks) - 1)
        train += [ks[i] for i in sorted(order[:n_train])]
        test += [ks[i] for i in sorted(order[n_train:])]
    return sorted(train), sorted(test)


def categories_first(keys: list[ObjectKey]) -> list[ObjectKey]:
    """``keys`` (sorted) reordered round-robin over their synsets: the first object of every
    category, then the second of every category, ... (a preview of N objects then shows
    min(N, categories) categories)."""
    by_synset: dict[str, list[ObjectKey]] = {}
    for key in sorted(keys):
        by_synset.setdefault(key.synset, []).append(key)
    rounds = max((len(v) for v in by_synset.values()), default=0)
    return [v[i] for i in range(rounds) for v in by_synset.values() if i < len(v)]


def complete_objects(root) -> list[ObjectKey]:
    """Objects whose View folder exists (the generator moves it into place last)."""
    view_root = Path(root) / VIEW_DIR
    if not view_root.is_dir():
        return []
    return sorted(ObjectKey(s.name, m.name) for s in view_root.iterdir() if s.is_dir()
                  for m in s.iterdir() if m.is_dir() and (m / EXTRA_FILES["cameras"]).is_file())
