"""Manifests and shards from someone else (issue 35): each malicious input, served by a real
http.server on 127.0.0.1, is read by `xmfnet eval`, `xmfnet train`, the loaders and (from a
downloaded copy) `vipc inspect`.

Every row asserts the exit status, one error line naming the culprit, no traceback, no
command run (the marker file of a ``pipe:`` entry never appears) and nothing written outside
the output and cache folders. Shard rows also run with ``--on-corrupt skip``: the bad shard
or sample is skipped and the run goes on. The attacker writes the manifest too, so a tampered
shard's manifest record carries its true size and sha256. A seeded fuzz run then flips bytes
and fields of real shards and manifests and finds no traceback and no hang.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import signal
import struct
import sys
import tarfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent / "vipcdata"))  # the test HTTP server

from _http import ShardServer  # noqa: E402

from vipcdata.cli import main as vipc  # noqa: E402
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks  # noqa: E402
from vipcdata.storage.check import inspect_path  # noqa: E402
from vipcdata.storage.codec import SampleError  # noqa: E402
from vipcdata.storage.errors import ShardError  # noqa: E402
from vipcdata.storage.fetch import ReadConfig, shard_location  # noqa: E402
from vipcdata.storage.shards import ShardConfig, shard_tree  # noqa: E402
from vipcdata.streaming.pairs import PairConfig  # noqa: E402
from vipcdata.streaming.source import SourceError, open_stream  # noqa: E402
from vipcdata.streaming.stream import StreamConfig  # noqa: E402
from xmfnet.checkpoints import save_model_file  # noqa: E402
from xmfnet.cli import main as xmf  # noqa: E402
from xmfnet.config import get_config  # noqa: E402
from xmfnet.nn import XMFnet  # noqa: E402

@pytest.fixture(scope="module")
def good(tmp_path_factory) -> dict[str, Path]:
    """A small tree's shards (one object per shard: a bad shard leaves good ones to go on
    with) and a checkpoint to evaluate."""
    root = tmp_path_factory.mktemp("untrusted")
    generate(procedural_tasks([("chair", 2), ("airplane", 2)], seed=0), root / "tree",
             GenerateConfig(views=2, size=64, points=256), progress=False, log=lambda m: None)
    shard_tree(root / "tree", root / "shards", ShardConfig(image_size=0, maxcount=1),
               workers=1, progress=False, log=lambda m: None)
    cfg = get_config("small")
    save_model_file(root / "small.pt", cfg, XMFnet(cfg).state_dict(), epoch=0)
    return {"shards": root / "shards", "ckpt": root / "small.pt"}


# -- tampering --------------------------------------------------------------------------------


@dataclass
class Site:
    """What a tampering step may refer to: the served folder ``pub`` (its ``train.json``), a
    private folder beside it on the same server, the server's URL and the marker file."""

    pub: Path
    private: Path
    url: str
    marker: Path

    @property
    def manifest(self) -> dict:
        return json.loads((self.pub / "train.json").read_text())

    def write_manifest(self, m) -> None:
        (self.pub / "train.json").write_text(json.dumps(m))

    def edit(self, fn: Callable[[dict], None]) -> None:
        m = self.manifest
        fn(m)
        self.write_manifest(m)

    def first_shard(self) -> Path:
        return self.pub / self.manifest["shardlist"][0]["url"]

    def members(self, shard: Path | None = None) -> list[tuple[tarfile.TarInfo, bytes]]:
        with tarfile.open(shard or self.first_shard()) as tar:
            return [(m, tar.extractfile(m).read()) for m in tar.getmembers()]

    def write_shard(self, members, shard: Path | None = None) -> None:
        """Rewrite the first shard and give its manifest record the new size and sha256."""
        shard = shard or self.first_shard()
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tar:
            for info, data in members:
                info = copy_info(info, size=len(data) if data is not None else 0)
                tar.addfile(info, io.BytesIO(data) if data is not None else None)
        self.write_raw(buf.getvalue(), shard)

    def write_raw(self, data: bytes, shard: Path | None = None) -> None:
        shard = shard or self.first_shard()
        shard.write_bytes(data)

        def fix(m):
            for rec in m["shardlist"]:
                if rec["url"] == shard.name:
                    rec["bytes"], rec["sha256"] = len(data), hashlib.sha256(data).hexdigest()
        self.edit(fix)


def copy_info(info: tarfile.TarInfo, **changes) -> tarfile.TarInfo:
    out = tarfile.TarInfo(changes.get("name", info.name))
    out.size, out.mode, out.mtime = changes.get("size", info.size), info.mode, info.mtime
    out.type = changes.get("type", info.type)
    out.linkname = changes.get("linkname", info.linkname)
    return out


def member(members, suffix: str) -> int:
    return next(k for k, (info, _) in enumerate(members) if info.name.endswith(suffix))


def with_member(site: Site, suffix: str, fn: Callable[[bytes], bytes]) -> None:
    """The first sample's members whose names end with ``suffix`` (a ``*`` in it stands for a
    view number: every view's) rewritten by ``fn``."""
    ms = site.members()
    head, _, tail = suffix.partition("*")
    for k, (info, data) in enumerate(ms):
        if info.name.endswith(suffix) or ("*" in suffix and head in info.name
                                          and info.name.endswith(tail)):
            ms[k] = (info, fn(data))
    site.write_shard(ms)


def with_meta(site: Site, fn: Callable[[dict], None]) -> None:
    def edit(data):
        meta = json.loads(data)
        fn(meta)
        return json.dumps(meta).encode()
    with_member(site, ".meta.json", edit)


def set_url(value: Callable[[Site], object]) -> Callable[[Site], None]:
    def make(site):
        site.edit(lambda m: m["shardlist"][0].update(url=value(site)))
    return make


def set_field(key: str, value) -> Callable[[Site], None]:
    def make(site):
        site.edit(lambda m: m["shardlist"][0].update({key: value}))
    return make


def add_member(kind: bytes, linkname: str = "") -> Callable[[Site], None]:
    """A link / device member in the first sample, named as one of its fields would be."""
    def make(site):
        ms = site.members()
        info = copy_info(ms[0][0], name=ms[0][0].name.replace(".meta.json", ".extra"),
                         type=kind, linkname=linkname)
        site.write_shard([ms[0], (info, None), *ms[1:]])
    return make


def rename_first(new: Callable[[str], str]) -> Callable[[Site], None]:
    def make(site):
        ms = site.members()
        ms[0] = (copy_info(ms[0][0], name=new(ms[0][0].name)), ms[0][1])
        site.write_shard(ms)
    return make


def duplicate_member(site: Site) -> None:
    ms = site.members()
    site.write_shard([ms[0], *ms])


def duplicate_key(site: Site) -> None:
    """The sample's meta.json again after another sample: its key appeared before (the
    manifest lists the three, so that readers go that far)."""
    ms = site.members()
    key = ms[0][0].name.split(".")[0]
    other = [(copy_info(info, name=info.name.replace(key, "other", 1)), data) for info, data in ms]
    site.write_shard([*ms, *other, ms[0]])
    site.edit(lambda m: m["shardlist"][0].update(nsamples=3))


def huge_member(site: Site) -> None:
    """A header claiming 2 GiB, then a few bytes: refused before anything is read into
    memory for it."""
    ms = site.members()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.GNU_FORMAT) as tar:
        for info, data in ms:
            tar.addfile(copy_info(info), io.BytesIO(data))
    head = tarfile.TarInfo(ms[-1][0].name.replace(".meta.json", ".big").rsplit(".", 1)[0]
                           + ".big")
    head.size = 2 << 30
    data = buf.getvalue().rstrip(b"\0")
    data += b"\0" * (-len(data) % 512) + head.tobuf(format=tarfile.GNU_FORMAT) + bytes(4096)
    site.write_raw(data)


def png(width: int, height: int, body: bytes, depth: int = 8) -> bytes:
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + \
            struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + \
        chunk(b"IEND", b"")


def png_claims(width: int, height: int) -> Callable[[Site], None]:
    def make(site):
        with_member(site, ".image_*.png", lambda d: d[:16] + struct.pack(">II", width, height)
                    + d[24:])
    return make


def zlib_bomb(site: Site) -> None:
    """Image PNGs of the size their boxes need whose pixels inflate to 64 MB: decoding stops
    at the header's size."""
    ms = site.members()
    meta = json.loads(ms[member(ms, ".meta.json")][1])
    bomb = zlib.compress(bytes(64 << 20), 9)
    for v, (_, _, h, w) in enumerate(meta["image_boxes"]):
        with_member(site, f".image_{v:02d}.png", lambda d: png(w, meta["image_channels"] * h, bomb))


def npy_claims(shape, body: int) -> Callable[[Site], None]:
    """partial.npy: a float32 header of ``shape``, then ``body`` bytes."""
    def make(site):
        header = f"{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}"
        header += " " * (-(len(header) + 11) % 64) + "\n"
        data = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode()
        with_member(site, ".partial.npy", lambda d: data + bytes(body))
    return make


def nan_npy(data: bytes) -> bytes:
    """The same array, every value NaN."""
    arr = np.load(io.BytesIO(data))
    buf = io.BytesIO()
    np.save(buf, np.full_like(arr, np.nan))
    return buf.getvalue()


def pickled_npy(site: Site) -> None:
    """An object array (a pickle): never loaded."""
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with_member(site, ".partial.npy", lambda d: buf.getvalue())


@dataclass(frozen=True)
class Row:
    """One malicious input: how the served folder is tampered with, the text the one error
    line must hold, and where it is caught: ``manifest`` (refused before any shard is
    opened, exit 2 from xmfnet as for any unusable --shards), ``shard`` (a shard given up,
    exit 1; skipped with --on-corrupt skip) or ``sample`` (one sample, skipped likewise)."""

    make: Callable[[Site], None]
    culprit: str
    level: str
    cache: bool = False  # run with --cache-dir (the sha256 row: a path built from it)


ROWS = {
    # -- manifest: names of shards the trust rule refuses
    "pipe: command": Row(set_url(lambda s: f"pipe:touch {s.marker} && cat {s.pub / 'train-000001.tar'}"),
                         "a command (pipe:)", "manifest"),
    "absolute local path": Row(set_url(lambda s: str(s.private / "secret.tar")), "an absolute path",
                               "manifest"),
    "file:// URL": Row(set_url(lambda s: f"file://{s.private / 'secret.tar'}"), "a URL of its own",
                       "manifest"),
    "another host": Row(set_url(lambda s: s.url.replace("127.0.0.1", "localhost") + "/pub/train-000000.tar"),
                        "a URL of its own", "manifest"),
    "same host, another folder": Row(set_url(lambda s: s.url + "/private/secret.tar"),
                                     "a URL of its own", "manifest"),
    "'..' above the folder": Row(set_url(lambda s: "../private/secret.tar"), "climbs above",
                                 "manifest"),
    "percent-encoded '..'": Row(set_url(lambda s: "%2e%2e/private/secret.tar"), "climbs above",
                                "manifest"),
    "backslash": Row(set_url(lambda s: "..\\private\\secret.tar"), "backslash", "manifest"),
    "url not a string": Row(set_url(lambda s: ["train-000000.tar"]), "is not a string", "manifest"),
    # -- manifest: fields
    "sha256 a path, with a cache": Row(set_field("sha256", "../../../../escape_train"),
                                       "not 64 hex digits", "manifest", cache=True),
    "bytes negative": Row(set_field("bytes", -1), "bytes is -1", "manifest"),
    "bytes past the bound": Row(set_field("bytes", 10 ** 16), "bytes is", "manifest"),
    "nsamples a string": Row(set_field("nsamples", "1"), "nsamples is '1'", "manifest"),
    "nsamples past the bound": Row(set_field("nsamples", 10 ** 12), "nsamples is", "manifest"),
    "shard category a path": Row(set_field("categories", {"../x": [1, 2]}), "'../x'", "manifest"),
    "category a path": Row(lambda s: s.edit(lambda m: m["categories"].update(
        {"../x": {"name": "../x", "samples": 0, "pairs": 0}})), "cannot name a category folder",
        "manifest"),
    "shard listed twice": Row(lambda s: s.edit(lambda m: m["shardlist"].append(m["shardlist"][0])),
                              "listed twice", "manifest"),
    "manifest a list": Row(lambda s: (s.pub / "train.json").write_text("[1, 2]"),
                           "not a vipc shard manifest", "manifest"),
    "manifest nested deeply": Row(lambda s: (s.pub / "train.json").write_text("[" * 100_000),
                                  "train.json", "manifest"),
    # -- shard: tar members
    "symlink member": Row(add_member(tarfile.SYMTYPE, "/etc/passwd"), "a symbolic link", "shard"),
    "hard link member": Row(add_member(tarfile.LNKTYPE, "/etc/passwd"), "a hard link", "shard"),
    "device member": Row(add_member(tarfile.CHRTYPE), "a device", "shard"),
    "FIFO member": Row(add_member(tarfile.FIFOTYPE), "a FIFO", "shard"),
    "absolute member name": Row(rename_first(lambda n: "/tmp/" + n), "an absolute or '..' name",
                                "shard"),
    "'..' member name": Row(rename_first(lambda n: "../" + n), "an absolute or '..' name", "shard"),
    "newline in a member name": Row(rename_first(lambda n: "a\n" + n), "control character",
                                    "shard"),
    "duplicate member": Row(duplicate_member, "a duplicate member", "shard"),
    "duplicate key": Row(duplicate_key, "a duplicate key", "shard"),
    "member of 2 GiB": Row(huge_member, "more than a sample may hold", "shard"),
    # -- sample: payloads against meta.json
    "PNG claims 50,000 x 50,000": Row(png_claims(50_000, 50_000), "PNG header says 50000 x 50000",
                                      "sample"),
    "PNG zlib bomb": Row(zlib_bomb, ".png: corrupt PNG", "sample"),
    "npy claims 3e9 x 3": Row(npy_claims((3_000_000_000, 3), 64), "unreadable partial.npy", "sample"),
    "npy of pickled objects": Row(pickled_npy, "partial.npy", "sample"),
    "npy of NaN cameras": Row(lambda s: with_member(s, ".K.npy", lambda d: nan_npy(d)),
                              "K.npy holds NaN", "sample"),
    "npy shape not partial_counts": Row(npy_claims((7, 3), 7 * 3 * 4), "partial_counts need", "sample"),
    "meta counts past the bound": Row(lambda s: with_meta(s, lambda m: m.update(partial_counts=[1 << 40] * m["views"])),
                                      "partial_counts", "sample"),
    "meta views past the bound": Row(lambda s: with_meta(s, lambda m: m.update(views=10 ** 9)),
                                     "meta.json views", "sample"),
    "meta image box outside the image": Row(lambda s: with_meta(s, lambda m: m["image_boxes"][0].__setitem__(2, 10 ** 6)),
                                            "image_boxes", "sample"),
    "meta not an object": Row(lambda s: with_member(s, ".meta.json", lambda d: b"[1]"),
                              "schema_version", "sample"),
}


@pytest.fixture
def site(good, tmp_path) -> Site:
    """A copy of the good shards at <server>/pub/, a private shard at <server>/private/."""
    root = tmp_path / "served"
    shutil.copytree(good["shards"], root / "pub")
    (root / "private").mkdir()
    shutil.copy(root / "pub" / "train-000000.tar", root / "private" / "secret.tar")
    return Site(root / "pub", root / "private", "", tmp_path / "marker")


def snapshot(folder: Path, leave_out: tuple[Path, ...]) -> dict[str, tuple[int, int]]:
    """Every file and folder below ``folder`` but those below ``leave_out`` and the folders
    that hold them: size, mtime."""
    seen = {}
    for p in [folder, *folder.rglob("*")]:
        if any(p == x or x in p.parents or p in x.parents for x in leave_out):
            continue
        st = p.stat()
        seen[str(p)] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return seen


def invoke(cli, argv: list[str]) -> tuple[int, str]:
    result = CliRunner().invoke(cli, argv)
    text = result.stderr + result.stdout
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        import traceback

        text += "".join(traceback.format_exception(result.exception))
    return result.exit_code, text


def command(consumer: str, manifest: str, good: dict, out: Path, cache: Path | None,
            skip: bool = False) -> tuple:
    reading = (["--cache-dir", str(cache)] if cache else []) + \
        (["--on-corrupt", "skip"] if skip else [])
    if consumer == "eval":
        return xmf, ["eval", "--checkpoint", str(good["ckpt"]), "--shards", manifest, "--split",
                     "train", "--workers", "0", "--batch-size", "1", "--out", str(out), *reading]
    if consumer == "train":
        return xmf, ["train", "--shards", manifest, "--out", str(out), "--preset", "small",
                     "--workers", "0", "--no-progress", "--batch-size", "1", "--epochs", "1",
                     *reading]
    return vipc, ["inspect", manifest, "--samples", "4", "--sheet", str(out / "sheet.png")]


def check_one_error(code: int, text: str, want_code: int, culprit: str) -> None:
    assert "Traceback" not in text, text
    assert code == want_code, text
    errors = [x for x in text.splitlines() if x.startswith(("Error", "PROBLEM"))]
    assert len(errors) == 1, text
    assert culprit in errors[0], text


CONSUMERS = ["eval", "train", "inspect"]


@pytest.mark.parametrize("consumer", CONSUMERS)
@pytest.mark.parametrize("name", list(ROWS))
def test_malicious_input(name, consumer, site, good, tmp_path):
    row = ROWS[name]
    if consumer == "train" and row.level != "manifest" and name not in (
            "symlink member", "PNG claims 50,000 x 50,000"):
        pytest.skip("train reads shards as eval does: two shard rows stand for the rest")
    out, cache = tmp_path / "w" / "x" / "y" / "z" / "out", tmp_path / "w" / "x" / "y" / "z" / "cache"
    with ShardServer(site.pub.parent) as server:
        site.url = server.url
        row.make(site)
        before = snapshot(tmp_path, (out, cache))
        local = consumer == "inspect"  # a downloaded copy: vipc inspect reads local files
        manifest = str(site.pub / "train.json") if local else f"{server.url}/pub/train.json"
        cli, argv = command(consumer, manifest, good, out, cache if row.cache else None)
        code, text = invoke(cli, argv)
        want = 1 if local or row.level != "manifest" else 2
        check_one_error(code, text, want, row.culprit)
        assert not site.marker.exists(), "a manifest ran a command"
        assert snapshot(tmp_path, (out, cache)) == before, "a file was written outside " \
                                                           "--out and --cache-dir"
        if consumer == "eval" and row.level != "manifest":  # skipped, and the rest goes on
            cli, argv = command(consumer, manifest, good, out, cache, skip=True)
            code, text = invoke(cli, argv)
            assert code == 0 and "Traceback" not in text, text
            skipped = [x for x in text.splitlines() if "vipcdata.loaders: skipped" in x]
            assert skipped and all(row.culprit in x for x in skipped), text
            assert "mean (over categories)" in text, text
            assert not site.marker.exists()
            assert snapshot(tmp_path, (out, cache)) == before


@pytest.mark.parametrize("name", list(ROWS))
def test_malicious_input_loader(name, site, tmp_path):
    """The loaders over HTTP: refused in one error of the library's own type naming the
    culprit; with ``errors="warn"`` a bad shard or sample is skipped and the rest read."""
    row = ROWS[name]
    with ShardServer(site.pub.parent) as server:
        site.url = server.url
        row.make(site)
        read = ReadConfig(retries=1, backoff=0.01, timeout=10,
                          cache_dir=str(tmp_path / "cache") if row.cache else None)
        url = f"{server.url}/pub/train.json"
        config = StreamConfig(batch_size=1, mode="once", shuffle=False, read=read,
                              pairs=PairConfig(points=64, image_size=32))
        with pytest.raises((SourceError, ShardError, SampleError)) as e:
            list(open_stream(url, "train", config))
        assert row.culprit in str(e.value) and "\n" not in str(e.value)
        if row.level != "manifest":
            stream = open_stream(url, "train", StreamConfig(**{**config.__dict__,
                                                               "errors": "warn"}))
            assert len(list(stream)) == 2  # two train shards of one object, one bad: 2 pairs
        assert not site.marker.exists()


def test_foreign_shards_when_allowed(site, good, tmp_path):
    """--allow-foreign-shards is the user's opt-in: the same absolute path and pipe: entries
    are then read (the command does run), and it is never the default."""
    site.edit(lambda m: m["shardlist"][0].update(url=str(site.private / "secret.tar")))
    site.edit(lambda m: m["shardlist"][1].update(
        url=f"pipe:touch {site.marker} && cat {site.pub / m['shardlist'][1]['url']}"))
    with ShardServer(site.pub.parent) as server:
        manifest = f"{server.url}/pub/train.json"
        code, text = invoke(*command("eval", manifest, good, tmp_path / "out", None))
        assert code == 2 and "--allow-foreign-shards" in text and not site.marker.exists()
        cli, argv = command("eval", manifest, good, tmp_path / "out", None)
        code, text = invoke(cli, [*argv, "--allow-foreign-shards"])
        assert code == 0, text
        assert site.marker.exists()
    code, text = invoke(vipc, ["inspect", str(site.pub / "train.json"), "--samples", "0",
                               "--allow-foreign-shards"])  # a local path is checked, never a pipe
    problems = [x for x in text.splitlines() if x.startswith("PROBLEM")]
    assert code == 1 and len(problems) == 1 and "pipe:" in problems[0], text
    assert "not a local file" in problems[0] and "shards: 1 ok, 1 bad" in text, text


def test_pipe_stays_for_the_command_line(good, tmp_path):
    """pipe: URLs the user types are run: the trust rule is for what a manifest says."""
    tar = sorted(good["shards"].glob("train-*.tar"))[0]
    marker = tmp_path / "typed"
    config = StreamConfig(batch_size=1, mode="resampled", epoch_batches=1,
                          pairs=PairConfig(points=64, image_size=32))
    stream = open_stream(f"pipe:touch {marker} && cat {tar}", "train", config)
    assert len(list(stream)) == 1 and marker.exists()


@pytest.mark.parametrize("name, why", [
    ("train-000000.tar", None), ("sub/dir/x.tar", None), ("a/../x.tar", None),
    ("pipe:cat x.tar", "a command"), ("PIPE:cat x.tar", "a URL of its own"),
    ("/etc/passwd", "an absolute path"), ("file:///etc/passwd", "a URL of its own"),
    ("https://elsewhere/x.tar", "a URL of its own"), ("s3://bucket/x.tar", "a URL of its own"),
    ("//elsewhere/x.tar", "an absolute path"), ("c:/x.tar", "a URL of its own"),
    ("../x.tar", "climbs above"), ("a/../../x.tar", "climbs above"),
    ("%2E%2E/x.tar", "climbs above"), ("x\n.tar", "control character"), ("", "not a shard name"),
])
def test_trust_rule(name, why, tmp_path):
    """shard_location's rule for local and HTTP manifests; a user's pipe: template quotes the
    manifest's name for the shell."""
    for base in (str(tmp_path / "train.json"), "http://host:1/d/train.json"):
        if why is None:
            assert shard_location(base, name, False).endswith(name)
        else:
            with pytest.raises(ShardError, match=why):
                shard_location(base, name, False)
    assert shard_location("/d/train.json", "a b.tar", False, "pipe:cat /d/{name}") == \
        "pipe:cat /d/'a b.tar'"


def test_symlink_out_of_a_local_manifest_folder(good, tmp_path):
    """A shard entry that is a symlink leading out of the manifest's folder is refused too."""
    pub = tmp_path / "pub"
    shutil.copytree(good["shards"], pub)
    first = json.loads((pub / "train.json").read_text())["shardlist"][0]["url"]
    (tmp_path / "elsewhere.tar").write_bytes((pub / first).read_bytes())
    (pub / first).unlink()
    (pub / first).symlink_to(tmp_path / "elsewhere.tar")
    report = inspect_path(pub / "train.json", samples=0)
    assert any("leads outside" in p for p in report.problems), report.problems


def test_shard_src_symlinks_and_fifos(good, tmp_path):
    """`vipc shard --src` of a tree it did not make: a file that is a symlink out of the tree
    or a FIFO is refused with the reason; the other objects are sharded."""
    import os

    tree = tmp_path / "tree"
    shutil.copytree(good["shards"].parent / "tree", tree, symlinks=True)
    images = sorted(tree.glob("ShapeNetViPC-View/*/*/rendering/00.png"))[:2]  # two objects
    outside = tmp_path / "outside.png"
    outside.write_bytes(images[0].read_bytes())
    images[0].unlink()
    images[0].symlink_to(outside)
    images[1].unlink()
    os.mkfifo(images[1])
    code, text = invoke(vipc, ["shard", "--src", str(tree), "--out", str(tmp_path / "out"),
                               "--no-progress", "--maxcount", "1"])
    assert "Traceback" not in text and code == 0, text
    assert "a symlink that leads outside the tree" in text and str(images[0]) in text, text
    assert "not a regular file" in text and str(images[1]) in text, text
    written = json.loads((tmp_path / "out" / "train.json").read_text())["samples"] + \
        json.loads((tmp_path / "out" / "test.json").read_text())["samples"]
    assert written == 2


# -- fuzz -------------------------------------------------------------------------------------

JUNK = [None, True, -1, 0, 2 ** 63, 1e308, float("nan"), "", "pipe:touch {marker}", "../x",
        "/etc/passwd", "%2e%2e/x", "x" * 1000, [], {}, [[0, 0, 1, 1]], {"a": [1, 2]}, [-1] * 4]


def mutate_json(value, rng: np.random.Generator, marker: Path):
    """One field of ``value`` (a random path into it) replaced by junk or dropped."""
    if isinstance(value, dict) and value and rng.random() < 0.8:
        key = list(value)[int(rng.integers(len(value)))]
        if rng.random() < 0.15:
            del value[key]
        else:
            value[key] = mutate_json(value[key], rng, marker)
        return value
    if isinstance(value, list) and value and rng.random() < 0.8:
        k = int(rng.integers(len(value)))
        value[k] = mutate_json(value[k], rng, marker)
        return value
    junk = JUNK[int(rng.integers(len(JUNK)))]
    return junk.format(marker=marker) if isinstance(junk, str) else junk


def fuzz_case(site: Site, rng: np.random.Generator) -> str:
    """Tamper with the served folder one way; returns what was done."""
    how = ["manifest field", "manifest bytes", "shard bytes", "shard bytes, re-signed",
           "meta.json field", "tar header bytes"][int(rng.integers(6))]
    if how == "manifest field":
        site.write_manifest(mutate_json(site.manifest, rng, site.marker))
    elif how == "manifest bytes":
        data = bytearray((site.pub / "train.json").read_bytes())
        for _ in range(int(rng.integers(1, 8))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        (site.pub / "train.json").write_bytes(bytes(data))
    elif how == "meta.json field":
        with_member(site, ".meta.json", lambda d: json.dumps(
            mutate_json(json.loads(d), rng, site.marker)).encode())
    else:
        data = bytearray(site.first_shard().read_bytes())
        span = 512 if how == "tar header bytes" else len(data)
        for _ in range(int(rng.integers(1, 16))):
            at = int(rng.integers(span))
            if how == "tar header bytes":  # some member's header
                at += 512 * int(rng.integers(len(data) // 512))
            data[at % len(data)] = int(rng.integers(256))
        if how == "shard bytes":
            site.first_shard().write_bytes(bytes(data))
        else:
            site.write_raw(bytes(data))
    return how


class Hang(Exception):
    pass


def test_fuzz(site, tmp_path):
    """A seeded fuzz run: 60 tampered folders, each read by the loader (both error modes,
    through to collated batches) and by `vipc inspect` (its contact sheet included): only the
    library's own one-line errors, no traceback, no hang (10 s each), no command run, nothing
    written outside the cache."""
    rng = np.random.default_rng(35)
    pristine = tmp_path / "pristine"
    shutil.copytree(site.pub, pristine)

    def alarm(*_):
        raise Hang()

    previous = signal.signal(signal.SIGALRM, alarm)
    try:
        with ShardServer(site.pub.parent) as server:
            for case in range(60):
                shutil.rmtree(site.pub)
                shutil.copytree(pristine, site.pub)
                how = fuzz_case(site, rng)
                cache = tmp_path / "cache"
                before = snapshot(tmp_path, (cache,))
                for errors in ("raise", "warn"):
                    config = StreamConfig(
                        batch_size=2, mode="once", shuffle=False, errors=errors,
                        pairs=PairConfig(points=64, image_size=32),
                        read=ReadConfig(retries=0, timeout=5, cache_dir=str(cache)))
                    signal.alarm(10)
                    try:
                        list(open_stream(f"{server.url}/pub/train.json", "train", config))
                    except (SourceError, ShardError, SampleError) as e:
                        assert "\n" not in str(e), (case, how, str(e))
                    except Hang:
                        pytest.fail(f"case {case} ({how}): the loader hung")
                    finally:
                        signal.alarm(0)
                signal.alarm(10)
                try:
                    code, text = invoke(vipc, ["inspect", str(site.pub / "train.json"),
                                               "--sheet", str(cache / "sheet.png")])
                except Hang:
                    pytest.fail(f"case {case} ({how}): vipc inspect hung")
                finally:
                    signal.alarm(0)
                assert code in (0, 1) and "Traceback" not in text, (case, how, text)
                assert not site.marker.exists(), (case, how)
                assert snapshot(tmp_path, (cache,)) == before, (case, how)
    finally:
        signal.signal(signal.SIGALRM, previous)
