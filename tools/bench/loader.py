"""Training pairs per second through a DataLoader: WebDataset shards, HDF5, and file by file.

    python tools/bench/loader.py [--work /tmp/vipc_bench] [--repeats 5] [--markdown]

Makes (once, cached under --work) two trees and their shards:

* ``generated``: ``vipc generate`` defaults (24 views, 224 px RGBA, 2048 points, cameras.json,
  silhouettes), 16 procedural objects in each of 6 categories;
* ``release-like``: the same objects rendered at 137 px and rewritten the way the public release
  stores them (no cameras.json or silhouettes, partials of 1,200..2,048 points, clouds at the
  3D-R2N2 scale, fov 25 in the metadata), so the file-by-file reader resizes every image as it
  must on the real release.

Each tree is sharded three times: ``<tree>-shards`` (PNG images, the default planar layout, plus
HDF5), ``<tree>-shards-raw`` (``--image-format raw``: uint8 image arrays, no decoding when
loading) and ``<tree>-shards-standard`` (``--image-layout standard``: a plain RGB(A) PNG per
view, decoded by libpng).

For each tree it times one epoch of the train split per round for each loader, the loaders built
once (persistent workers) and interleaved round by round so that load from other processes hits
all of them alike:

* ``shards``: :class:`vipcdata.loaders.ShardStream` (exact mode, default pairing: random image
  view, 2048 random points, black background) through :func:`vipcdata.loaders.make_loader`;
* ``shards-reference``: the same with ``PairConfig.reference()`` (3,500 points, alpha dropped);
* ``shards-raw``, ``shards-raw-reference``: the same two over the raw shards;
* ``shards-standard``, ``shards-standard-reference``: the same two over the standard-layout
  shards;
* ``shards-unverified``, ``shards-raw-unverified``: ``shards`` and ``shards-raw`` without the
  size and sha256 checks (``ReadConfig(verify=False)``): the cost of verifying. The records of
  verified files (:mod:`vipcdata.storage.verified`) start empty in every run, so the first round
  of a verified local loader hashes each shard once, as on a machine that never read them;
* ``shards-http``, ``shards-raw-http``: ``shards`` and ``shards-raw`` with the manifest and
  shards over HTTP from 127.0.0.1 (Python's http.server in its own process, started here,
  sending files with ``sendfile`` as static servers and object stores' front ends do; verified
  as they stream): the cost of reading remotely, against the local files. The server shares
  this machine's cores with the loader.
* ``hdf5``: :class:`vipcdata.loaders.HDF5Pairs` through ``make_loader``;
* ``files``: :class:`vipcdata.streaming.reference.ReferenceTreeDataset`, the reference loader's way (two
  pickles, a PIL PNG and the metadata text per pair) with torch's default collation.

* ``authors`` (with ``--reference-dir``, a checkout of the authors' code, github
  diegovalsesia/XMFnet, and torchvision installed): their supervised training loader,
  ``dataloader.ViPCDataLoader``, run unmodified from a temporary copy (xmfnet/reference_code.py),
  through a DataLoader with the same batch size and workers.

With ``--first-pass``, the records are emptied and the loaders built again (new workers) before
every round: each round measures the first verifying pass.

With ``--read``, instead: the CPU cost of reading alone (the tar reader over every train shard,
no decoding), in CPU seconds of this process per MB, for local files verified (first read),
local files already verified, unverified, and HTTP verified and unverified;
medians over ``--repeats``. CPU time, not wall time, so that other load on the machine does not
move it.

Every loader delivers the batch contract's float32 images. A round's rate counts the pairs after
its first batch, from that batch's arrival to the end of the epoch. Reported: the median over the
rounds (the first, with the workers' warm-up, included) and its ratio to ``files``, and the
median of the per-round ratios.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from vipcdata import layout
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.loaders import HDF5Pairs, ShardStream, StreamConfig, make_loader
from vipcdata.pairs import PairConfig
from vipcdata.storage.fetch import ReadConfig
from vipcdata.storage.shards import ShardConfig, shard_tree
from vipcdata.streaming.reference import ReferenceTreeDataset

CATEGORIES = ("airplane", "chair", "car", "table", "lamp", "sofa")


def prepare(work: Path, per_category: int, progress: bool,
            kinds=("generated", "release-like")) -> dict[str, Path]:
    """{kind: tree}, each with its shards in ``<tree>-shards``."""
    tasks = procedural_tasks([(c, per_category) for c in CATEGORIES], seed=0)
    workers = os.cpu_count() or 1
    trees = {k: v for k, v in {"generated": work / "tree", "release-like": work / "release"}
             .items() if k in kinds}
    generate(tasks, work / "tree", GenerateConfig(), workers=workers, progress=progress)
    if "release-like" in trees and not (trees["release-like"] / layout.TRAIN_LIST).is_file():
        gen137 = work / "tree137"
        generate(tasks, gen137, GenerateConfig(size=137), workers=workers, progress=progress)
        release_like(gen137, trees["release-like"])
    for tree in trees.values():
        shard_tree(tree, Path(f"{tree}-shards"),
                   ShardConfig(formats=("webdataset", "hdf5"), maxcount=16),
                   workers=workers, progress=progress)
        shard_tree(tree, Path(f"{tree}-shards-raw"),
                   ShardConfig(maxcount=16, image_format="raw"), workers=workers,
                   progress=progress)
        shard_tree(tree, Path(f"{tree}-shards-standard"),
                   ShardConfig(maxcount=16, image_layout="standard"), workers=workers,
                   progress=progress)
    return trees


def release_like(src: Path, dst: Path, seed: int = 0) -> None:
    """Rewrite a generated tree as the public release stores it (see the module docstring)."""
    rng = np.random.default_rng(seed)
    scale = 1.75 / GenerateConfig().sampling.max_distance()  # 3D-R2N2 units: d = ratio * 1.75
    for key in layout.complete_objects(src):
        for tree in (layout.PARTIAL_DIR, layout.GT_DIR):
            key.dir(dst, tree).mkdir(parents=True, exist_ok=True)
        for v in range(GenerateConfig().views):
            part = layout.read_dat(layout.partial_path(src, key, v))
            keep = rng.choice(len(part), int(rng.integers(1200, len(part) + 1)), replace=False)
            layout.partial_path(dst, key, v).write_bytes(layout.dat_bytes(part[keep] * scale))
            gt = layout.read_dat(layout.gt_path(src, key, v))
            layout.gt_path(dst, key, v).write_bytes(layout.dat_bytes(gt * scale))
        rdir = layout.rendering_dir(dst, key)
        shutil.copytree(layout.rendering_dir(src, key), rdir, dirs_exist_ok=True)
        lines = (rdir / "rendering_metadata.txt").read_text().splitlines()
        (rdir / "rendering_metadata.txt").write_text("".join(
            " ".join(line.split()[:4] + ["25"]) + "\n" for line in lines))
    for name in (layout.TRAIN_LIST, layout.TEST_LIST):
        shutil.copy(src / name, dst / name)


def loaders(tree: Path, batch: int, workers: int, reference_dir: str | None = None,
            http: str | None = None) -> dict:
    shards = Path(f"{tree}-shards")

    def stream(pairs, where=shards, read=ReadConfig()):
        return make_loader(ShardStream(where if isinstance(where, str) else where / "train.json",
                                       StreamConfig(batch_size=batch, pairs=pairs, read=read)),
                           num_workers=workers)

    def url(folder: str) -> str:
        if http is None:
            raise SystemExit("the -http loaders need the HTTP server (started by main)")
        return f"{http}/{folder}/train.json"

    items = layout.read_list(tree / layout.TRAIN_LIST)

    def authors():
        from xmfnet.reference_code import load_reference_dataset

        dataset = load_reference_dataset(reference_dir)(str(tree / layout.TRAIN_LIST), str(tree), "train")
        return DataLoader(dataset, batch_size=batch, shuffle=True, num_workers=workers, drop_last=True,
                          persistent_workers=workers > 0)

    return {
        "authors": authors,
        "shards": lambda: stream(PairConfig()),
        "shards-reference": lambda: stream(PairConfig.reference()),
        "shards-raw": lambda: stream(PairConfig(), Path(f"{tree}-shards-raw")),
        "shards-raw-reference": lambda: stream(PairConfig.reference(),
                                               Path(f"{tree}-shards-raw")),
        "shards-standard": lambda: stream(PairConfig(), Path(f"{tree}-shards-standard")),
        "shards-standard-reference": lambda: stream(PairConfig.reference(),
                                                    Path(f"{tree}-shards-standard")),
        "shards-unverified": lambda: stream(PairConfig(), read=ReadConfig(verify=False)),
        "shards-raw-unverified": lambda: stream(PairConfig(), Path(f"{tree}-shards-raw"),
                                                ReadConfig(verify=False)),
        "shards-http": lambda: stream(PairConfig(), url(f"{tree.name}-shards")),
        "shards-raw-http": lambda: stream(PairConfig(), url(f"{tree.name}-shards-raw")),
        "hdf5": lambda: make_loader(HDF5Pairs(shards / "train.h5"), batch_size=batch,
                                    num_workers=workers),
        "files": lambda: DataLoader(ReferenceTreeDataset(tree, items), batch_size=batch,
                                    shuffle=True, num_workers=workers, drop_last=True,
                                    persistent_workers=workers > 0),
    }


def read_costs(work: Path, trees, repeats: int) -> None:
    """``--read``: CPU ms per MB of reading each train shard through the tar reader."""
    import json

    from vipcdata.storage import fetch
    from vipcdata.storage.tar_reader import iter_tar

    server, http = http_server(work)
    try:
        for tree in trees.values():
            for folder in (f"{tree.name}-shards", f"{tree.name}-shards-raw"):
                recs = json.loads((work / folder / "train.json").read_text())["shardlist"]
                total = sum(r["bytes"] for r in recs) / 1e6

                def cost(base, verify=True, fresh=False):
                    if fresh:
                        fresh_records(work)
                    t = time.process_time()
                    for r in recs:
                        s = fetch.open_shard(f"{base}/{r['url']}", r["bytes"], r["sha256"],
                                             ReadConfig(verify=verify))
                        for _ in iter_tar(s, r["url"]):
                            pass
                        s.finish()
                        s.close()
                    return 1e3 * (time.process_time() - t) / total

                kinds = {"local, verified (first read)": (str(work / folder), True, True),
                         "local, verified before": (str(work / folder), True, False),
                         "local, unverified": (str(work / folder), False, False),
                         "http, verified": (f"{http}/{folder}", True, False),
                         "http, unverified": (f"{http}/{folder}", False, False)}
                got = {k: [] for k in kinds}
                for _ in range(repeats):
                    for k, a in kinds.items():
                        got[k].append(cost(*a))
                print(f"{folder} ({total:.0f} MB in {len(recs)} train shards): CPU ms per MB, "
                      f"medians of {repeats}")
                for k, v in got.items():
                    print(f"  {k:<30} {statistics.median(v):.3f}")
    finally:
        server.terminate()
        server.wait()


def fresh_records(work: Path) -> None:
    """No shard known as verified (vipcdata.storage.verified), in this process or on disk: the
    next read of each pays the first verifying pass, as on a machine that never read it."""
    from vipcdata.storage import verified

    records = work / "verified-records"
    shutil.rmtree(records, ignore_errors=True)
    os.environ[verified.ENV] = str(records)  # the loader's workers inherit it
    verified.forget_all()


def cpu_seconds(loader) -> float:
    """CPU time (user + system) so far of this process and the loader's worker processes."""
    import resource

    use = resource.getrusage(resource.RUSAGE_SELF)
    total = use.ru_utime + use.ru_stime
    inner = getattr(loader, "loader", loader)  # a PairLoader's DataLoader
    for w in getattr(getattr(inner, "_iterator", None), "_workers", None) or []:
        try:
            fields = Path(f"/proc/{w.pid}/stat").read_text().rpartition(")")[2].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return total


def run_once(loader) -> tuple[float, float]:
    """Pairs per second after the first batch, over one epoch, and CPU milliseconds per pair
    (this process and the workers over the same span; robust to other load on the machine)."""
    t0, n = None, 0
    for b in loader:
        if t0 is None:
            t0, c0 = time.perf_counter(), cpu_seconds(loader)
            continue
        n += len(b["partial"]) if isinstance(b, dict) else len(b[0])  # the authors' loader: tuples
    return n / (time.perf_counter() - t0), 1e3 * (cpu_seconds(loader) - c0) / n


def bench(tree: Path, names, args, http: str | None = None) -> list[tuple]:
    make = loaders(tree, args.batch_size, args.workers, args.reference_dir, http)
    built = {name: make[name]() for name in names}
    rates = {name: [] for name in names}
    cpu = {name: [] for name in names}
    for r in range(args.repeats):
        if args.first_pass and r:  # every round a first verifying pass: no record, new workers
            built.clear()  # the last round's workers end
            fresh_records(args.work)
            built = {name: make[name]() for name in names}
        for name in names[r % len(names):] + names[:r % len(names)]:  # rotate the order
            loader = built[name]
            for target in (loader, getattr(loader, "dataset", None)):
                if hasattr(target, "set_epoch"):
                    target.set_epoch(r)
                    break
            rate, ms = run_once(loader)
            rates[name].append(rate)
            cpu[name].append(ms)
        print(f"{tree.name} round {r + 1}: " + ", ".join(f"{n} {rates[n][-1]:.0f}"
                                                        for n in names), file=sys.stderr)
    def versus(name, base):
        if base not in rates:
            return "-", "-"
        med = statistics.median(rates[name]) / statistics.median(rates[base])
        rounds = statistics.median(a / b for a, b in zip(rates[name], rates[base]))
        return f"{med:.1f}x", f"{rounds:.1f}x"

    for name in names:  # the variants against their baseline, measured in the same rounds
        for suffix in ("-unverified", "-http"):
            if not name.endswith(suffix):
                continue
            base = name[:-len(suffix)]
            if base in rates:
                checked, other = (base, name) if suffix == "-unverified" else (name, base)
                med = statistics.median(rates[checked]) / statistics.median(rates[other])
                rounds = statistics.median(a / b for a, b in zip(rates[checked], rates[other]))
                first = rates[checked][0] / rates[other][0]
                cmed = statistics.median(cpu[other]) / statistics.median(cpu[checked])
                cfirst = cpu[other][0] / cpu[checked][0]
                print(f"{tree.name}: {checked} / {other}: pairs/s {med:.3f} (medians), "
                      f"{rounds:.3f} (per-round median), {first:.3f} (first round); CPU per "
                      f"pair {other} / {checked}: {cmed:.3f} (medians), {cfirst:.3f} "
                      f"(first round)")
    for name in names:  # the standard image layout against the planar one, same rounds
        base = name.replace("-standard", "")
        if base != name and base in rates:
            med = statistics.median(rates[base]) / statistics.median(rates[name])
            rounds = statistics.median(a / b for a, b in zip(rates[base], rates[name]))
            cmed = statistics.median(cpu[name]) / statistics.median(cpu[base])
            print(f"{tree.name}: {base} (planar) / {name}: pairs/s {med:.3f} (medians), "
                  f"{rounds:.3f} (per-round median); CPU per pair {name} / {base}: "
                  f"{cmed:.3f} (medians)")
    for name in names:
        print(f"{tree.name} {name}: CPU ms per pair (loader processes): median "
              f"{statistics.median(cpu[name]):.3f}, rounds " +
              ", ".join(f"{c:.3f}" for c in cpu[name]))
    return [(name, statistics.median(rates[name]), min(rates[name]), max(rates[name]),
             *versus(name, "files"), *versus(name, "authors")) for name in names]


def serve(root: str, port: int) -> None:
    """A static file server on 127.0.0.1 (http.server, bodies sent with ``sendfile``)."""
    import functools
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    class Handler(SimpleHTTPRequestHandler):
        def copyfile(self, source, outputfile):
            self.wfile.flush()
            self.connection.sendfile(source)

        def log_message(self, *args):
            pass

    ThreadingHTTPServer(("127.0.0.1", port),
                        functools.partial(Handler, directory=root)).serve_forever()


def http_server(root: Path):
    """:func:`serve` on ``root`` in its own process: (process, base URL)."""
    import socket
    import subprocess
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(root), str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120  # its imports take a while on a busy machine
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            urllib.request.urlopen(url, timeout=1).close()
            return proc, url
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"the HTTP server did not start (exit status {proc.poll()})")


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--serve"]:  # the HTTP server process of the -http loaders
        return serve(argv[1], int(argv[2]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/vipc_bench"))
    ap.add_argument("--per-category", type=int, default=16,
                    help="Objects per category (6 categories, 80%% in train).")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", help="Comma-separated subset of loaders.")
    ap.add_argument("--trees", default="generated,release-like")
    ap.add_argument("--markdown", action="store_true", help="Print markdown tables too.")
    ap.add_argument("--reference-dir", help="A checkout of the authors' code: adds their loader.")
    ap.add_argument("--first-pass", action="store_true",
                    help="Forget verified shards and start new workers before every round, so "
                         "that each round of a verified loader hashes every local shard.")
    ap.add_argument("--read", action="store_true",
                    help="Only the CPU cost of reading and verifying shards (see above).")
    args = ap.parse_args(argv)
    fresh_records(args.work)  # shards made now are recorded there, not in the user's records
    trees = prepare(args.work, args.per_category, sys.stderr.isatty(),
                    tuple(args.trees.split(",")))
    fresh_records(args.work)
    if args.read:
        return read_costs(args.work, trees, args.repeats)
    names = args.only.split(",") if args.only else [
        "shards-raw", "shards-raw-reference", "shards", "shards-reference", "hdf5", "files"] + (
        ["authors"] if args.reference_dir else [])
    server, http = http_server(args.work) if any(n.endswith("-http") for n in names) \
        else (None, None)
    try:
        load_before = os.getloadavg()
        results = {kind: bench(trees[kind], names, args, http) for kind in args.trees.split(",")}
        load_after = os.getloadavg()
    finally:
        if server is not None:
            server.terminate()
            server.wait()
    pairs = len(layout.read_list((args.work / "tree") / layout.TRAIN_LIST))
    print(f"{pairs} train pairs per epoch, batch {args.batch_size}, {args.workers} workers, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, load average "
          f"{load_before[0]:.1f} -> {load_after[0]:.1f}")
    for kind, rows in results.items():
        print(f"{kind}:")
        for name, med, lo, hi, ratio, rounds, a_ratio, a_rounds in rows:
            print(f"  {name:<21} {med:8.0f} pairs/s (min {lo:.0f}, max {hi:.0f})  vs files "
                  f"{ratio} (per round {rounds})  vs authors {a_ratio} (per round {a_rounds})")
    if args.markdown:
        print("\n| tree | loader | pairs/s (median) | min - max | vs files (medians) | "
              "vs files (per-round median) | vs authors (medians) | vs authors (per-round median) |"
              "\n|---|---|---|---|---|---|---|---|")
        for kind, rows in results.items():
            for name, med, lo, hi, ratio, rounds, a_ratio, a_rounds in rows:
                print(f"| {kind} | {name} | {med:.0f} | {lo:.0f} - {hi:.0f} | {ratio} | "
                      f"{rounds} | {a_ratio} | {a_rounds} |")


if __name__ == "__main__":
    main()
