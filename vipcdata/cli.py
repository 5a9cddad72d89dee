"""`vipc`: the command line of vipcdata; a thin layer over the library."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from . import layout
from .cameras import CameraSampling
from .executors import EXECUTORS, Executor, start
from .generation import procedural
from .generation.corpus import SHEET_CELL
from .generation.partial import METHODS as PARTIAL_METHODS
from .sensors import SENSOR_CHOICES, sensor_model
from .storage.locations import FOREIGN_HELP
from .storage.schema import IMAGE_FORMATS, IMAGE_LAYOUTS
from .storage.shards import ORDERS


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError:
        raise click.BadParameter(f"expected LOW,HIGH, got {text!r}", param_hint=name) from None
    return low, high


def executor_options(fn):
    """``--executor``, ``--ray-address``, ``--ray-cpus-per-task`` (vipcdata.executors)."""
    fn = click.option("--ray-cpus-per-task", type=float,
                      help="CPUs Ray reserves per object (default 1).")(fn)
    fn = click.option("--ray-address", default=None,
                      help="Ray cluster: auto (a running one, e.g. under `ray job submit`), "
                           "HOST:PORT or ray://HOST:PORT; default a local Ray.")(fn)
    return click.option("--executor", "executor_kind", default="local", show_default=True,
                        type=click.Choice(EXECUTORS),
                        help="local: --workers processes here; ray: tasks on a Ray cluster "
                             "(pip install 'vipc-toolkit[ray]'; paths must be seen by "
                             "every node).")(fn)


def _executor(kind: str, workers: int, address, cpus_per_task) -> Executor:
    if kind != "ray" and (address is not None or cpus_per_task is not None):
        given = " and ".join(o for o, v in (("--ray-address", address),
                                            ("--ray-cpus-per-task", cpus_per_task)) if v is not None)
        warn(f"{given} ignored: they are for --executor ray")
        address, cpus_per_task = None, None
    cpus_per_task = 1.0 if cpus_per_task is None else cpus_per_task
    try:
        executor = Executor(kind=kind, workers=workers, ray_address=address,
                            ray_cpus_per_task=cpus_per_task)
        start(executor)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    except ConnectionError as e:
        raise click.UsageError(f"--ray-address {address}: {e}") from None
    click.echo(f"executor: {executor.describe()}", err=True)
    return executor


def warn(message: str) -> None:
    """One line on stderr for an option that is accepted but has no effect here."""
    click.echo(f"warning: {message}", err=True)


@click.group()
def main():
    """Make, pack and inspect ShapeNet-ViPC-style data."""


@main.command()
@click.option("--meshes", help="ShapeNetCore v1/v2 tree, folder, glob, or list file of meshes.")
@click.option("--procedural", "procedural_spec",
              help="Bundled shape families, e.g. airplane:50,chair:50 or all:10.")
@click.option("--category", help="Category (name or synset) for meshes outside synset folders.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 256))
@click.option("--views", default=24, show_default=True, type=int)
@click.option("--size", default=224, show_default=True, type=int, help="Image size in pixels.")
@click.option("--points", default=2048, show_default=True, type=int,
              help="Points per partial (and per complete cloud).")
@click.option("--complete-points", default=0, type=int,
              help="Points in the complete cloud, if more than --points.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--limit", default=0, type=int, help="Use only the first N inputs.")
@click.option("--partial-method", default="samples", show_default=True,
              type=click.Choice(PARTIAL_METHODS))
@click.option("--background", default="transparent", show_default=True,
              type=click.Choice(["transparent", "black"]))
@click.option("--train-fraction", default=0.8, show_default=True, type=float)
@click.option("--azimuth", default="0,360", show_default=True, help="Degrees, LOW,HIGH.")
@click.option("--elevation", default="25,30", show_default=True, help="Degrees, LOW,HIGH.")
@click.option("--distance-ratio", default="0.65,0.95", show_default=True, help="LOW,HIGH.")
@click.option("--fov", default=CameraSampling().fov_deg, show_default=True, type=float,
              help="Horizontal field of view, degrees.")
@click.option("--sensor", default="none", show_default=True,
              help="Depth-sensor errors in the partials (with --partial-method depth): "
                   f"{', '.join(SENSOR_CHOICES)}, or a JSON file of vipcdata.sensors.SensorModel "
                   "fields.")
@click.option("--save-meshes", is_flag=True, help="Also write normalised meshes as PLY.")
@click.option("--preview", "preview_count", default=0, type=int,
              help="Write a contact sheet of the first N objects to OUT/preview.png.")
@click.option("--no-progress", is_flag=True)
@executor_options
def generate(meshes, procedural_spec, category, out, workers, views, size, points,
             complete_points, seed, limit, partial_method, background, train_fraction, azimuth,
             elevation, distance_ratio, fov, sensor, save_meshes, preview_count, no_progress,
             executor_kind, ray_address, ray_cpus_per_task):
    """Render views, build partial and complete clouds, write a ShapeNet-ViPC tree."""
    from .generation.generate import GenerateConfig, mesh_tasks, procedural_tasks
    from .generation.generate import generate as run
    from .generation.meshes import MeshError, find_meshes

    if bool(meshes) == bool(procedural_spec):
        raise click.UsageError("give exactly one of --meshes or --procedural")
    if category and procedural_spec:
        warn("--category is ignored with --procedural (its families name their categories)")
    try:
        sampling = CameraSampling(azimuth_deg=_range(azimuth, "--azimuth"),
                                  elevation_deg=_range(elevation, "--elevation"),
                                  distance_ratio=_range(distance_ratio, "--distance-ratio"),
                                  fov_deg=fov)
        cfg = GenerateConfig(views=views, size=size, points=points,
                             complete_points=complete_points, seed=seed,
                             partial_method=partial_method, background=background,
                             train_fraction=train_fraction, save_meshes=save_meshes,
                             sampling=sampling, sensor=sensor_model(sensor))
        if meshes:
            tasks = mesh_tasks(find_meshes(meshes, category))
        else:
            tasks = procedural_tasks(procedural.parse_spec(procedural_spec), seed)
    except (ValueError, MeshError, FileNotFoundError) as e:
        raise click.UsageError(str(e)) from None
    if limit > 0:
        tasks = tasks[:limit]
    if not tasks:
        raise click.UsageError(f"no meshes found in {meshes}")
    executor = _executor(executor_kind, workers, ray_address, ray_cpus_per_task)
    try:
        summary = run(tasks, out, cfg, progress=not no_progress, executor=executor)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    if preview_count > 0:
        _write_preview(out, layout.categories_first(layout.complete_objects(out))[:preview_count],
                       out / "preview.png")
    if summary.done + summary.skipped == 0:
        sys.exit(1)


def _write_preview(root: Path, keys, path: Path, views: int = 6) -> None:
    from .drawing import write_sheet
    from .storage.preview import dataset_sheet

    if not keys:
        click.echo("preview: no complete objects to show", err=True)
        return
    write_sheet(path, dataset_sheet(root, keys, views))
    click.echo(f"preview: {path}", err=True)


@main.command()
@click.argument("target", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path),
              help="PNG path (default: ROOT/preview.png, or ROOT/previews/<synset>_<model>.png "
                   "for one object).")
@click.option("--views", default=6, show_default=True, type=int)
@click.option("--objects", default=4, show_default=True, type=int,
              help="Objects shown when TARGET is a dataset root: one per category first.")
def preview(target, out, views, objects):
    """Contact sheet of DIR/OBJECT (a model folder in any of the trees) or of a dataset root."""
    target = target.resolve()
    if (target / layout.VIEW_DIR).is_dir():
        root, keys = target, layout.categories_first(layout.complete_objects(target))[:objects]
    else:
        tree_dir = target.parent.parent
        if tree_dir.name not in layout.TREES:
            raise click.UsageError(f"{target}: neither a dataset root nor "
                                   f"<root>/<tree>/<synset>/<model>")
        root, keys = tree_dir.parent, [layout.ObjectKey(target.parent.name, target.name)]
    if out is None:
        out = root / "preview.png" if len(keys) != 1 or target == root else \
            root / "previews" / f"{keys[0].synset}_{keys[0].model}.png"
    _write_preview(root, keys, out, views)


@main.command()
@click.option("--src", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="A ShapeNet-ViPC-layout tree (ours or the public release).")
@click.option("--out", required=True,
              help="Output folder, or an fsspec URL (s3://bucket/shards, gs://..., with the "
                   "user's fsspec backend): shards are made in --staging and uploaded as each "
                   "completes, manifests last.")
@click.option("--staging", type=click.Path(file_okay=False, path_type=Path),
              help="Local folder for a URL --out (default ~/.cache/vipc/staging/<hash>; a "
                   "rerun resumes there).")
@click.option("--format", "fmt", default="webdataset", show_default=True,
              type=click.Choice(["webdataset", "hdf5", "both"]))
@click.option("--split-lists", help="List files, comma separated: train_list2.txt,test_list2.txt "
                                    "(split = name before _list) or train=a.txt,test=b.txt. "
                                    "Default: the tree's train_list.txt/test_list.txt (ours), "
                                    "else train_list2.txt/test_list2.txt (the public release), "
                                    "else --by-object 0.8.")
@click.option("--by-object", type=float, help="Split by object: this fraction per category "
                                               "in train, the rest in test.")
@click.option("--categories", help="Names or synset ids, comma separated (default: all).")
@click.option("--maxsize", default="1GB", show_default=True, help="Bytes per shard (0: no limit).")
@click.option("--maxcount", default=0, type=int, help="Samples (objects) per shard.")
@click.option("--image-size", default=224, show_default=True, type=int,
              help="Stored image side; 137 px release images are resized (0: keep).")
@click.option("--image-format", default="png", show_default=True,
              type=click.Choice(IMAGE_FORMATS),
              help="png, or raw uint8 arrays: no decoding when loading, ~4.7x the bytes "
                   "(WebDataset only).")
@click.option("--image-layout", default="planar", show_default=True,
              type=click.Choice(IMAGE_LAYOUTS),
              help="PNG images: planar (each view's RGB(A) planes cropped and stacked in one "
                   "greyscale PNG: the fast path) or standard (plain per-view RGBA PNGs that "
                   "any viewer and WebDataset's own decoders read; slower to load).")
@click.option("--depth", is_flag=True,
              help="Also store every view's depth map (trees of `vipc generate` only): for "
                   "sensor partials at load time (xmfnet train/eval --sensor).")
@click.option("--order", default="shuffled", show_default=True, type=click.Choice(ORDERS),
              help="Objects in the shards: in a fixed pseudo-random order that mixes the "
                   "categories (what a shuffle buffer needs to give mixed batches), or as listed "
                   "(sorted: each category in few shards, for --categories fetches).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seed of --by-object.")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(1, 256))
@click.option("--no-progress", is_flag=True)
@executor_options
def shard(src, out, staging, fmt, split_lists, by_object, categories, maxsize, maxcount,
          image_size, image_format, image_layout, depth, order, seed, workers, no_progress,
          executor_kind, ray_address, ray_cpus_per_task):
    """Pack a tree into WebDataset shards and/or HDF5, one sample per object, per split.

    \b
    Layout: <split>-NNNNNN.tar (a sample per object) + <split>.json; docs/FORMAT.md
    """
    from .storage.remote import is_url
    from .storage.shards import ShardConfig, parse_size, shard_tree
    from .storage.tree import SplitSpec, default_split, resolve_categories, split_name

    if split_lists and by_object is not None:
        raise click.UsageError("give --split-lists or --by-object, not both")
    try:
        cats = tuple(sorted(resolve_categories(categories.split(",")))) if categories else ()
        if split_lists:
            lists = tuple(tuple(x.split("=", 1)) if "=" in x else (split_name(x), x)
                          for x in split_lists.split(",") if x.strip())
            spec = SplitSpec(lists=lists, categories=cats, seed=seed)
        elif by_object is not None:
            if not 0.0 <= by_object <= 1.0:
                raise ValueError("--by-object must be in [0, 1]")
            spec = SplitSpec(by_object=by_object, categories=cats, seed=seed)
        else:
            base = default_split(src)
            spec = SplitSpec(lists=base.lists, by_object=base.by_object, categories=cats,
                             seed=seed)
        formats = ("webdataset", "hdf5") if fmt == "both" else (fmt,)
        cfg = ShardConfig(formats=formats, maxsize=parse_size(maxsize), maxcount=maxcount,
                          image_size=image_size, image_format=image_format, split=spec,
                          depth=depth, order=order, image_layout=image_layout)
        if staging and not is_url(out):
            raise ValueError("--staging is for an fsspec URL --out")
        executor = _executor(executor_kind, workers, ray_address, ray_cpus_per_task)
        summary = shard_tree(src, out if is_url(out) else Path(out), cfg,
                             progress=not no_progress, executor=executor, staging=staging)
    except (ValueError, FileNotFoundError, OSError) as e:
        raise click.UsageError(str(e)) from None
    if not any(s.written or s.resumed or s.skipped for s in summary.splits):
        sys.exit(1)


@main.command("repair-pickles")
@click.argument("tree", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--no-progress", is_flag=True)
def repair_pickles(tree, no_progress):
    """Make a tree's .dat pickles loadable under numpy 1.x too.

    Trees written by earlier versions under numpy >= 2 name numpy._core, which numpy < 1.26
    (the reference code's environment) cannot import. Each such file is rewritten in place,
    atomically; the array bytes are unchanged.
    """
    from tqdm import tqdm

    files = sorted(p for d in (layout.PARTIAL_DIR, layout.GT_DIR) for p in (tree / d).rglob("*.dat"))
    if not files:
        raise click.UsageError(f"{tree}: no .dat files under {layout.PARTIAL_DIR}/ or {layout.GT_DIR}/")
    fixed = failed = 0
    for path in tqdm(files, desc="repair", unit="file", disable=no_progress):
        try:
            fixed += layout.repair_dat(path)
        except OSError as e:
            failed += 1
            click.echo(f"{path}: {e.strerror or e}", err=True)
    click.echo(f"{fixed} of {len(files)} files rewritten, {len(files) - fixed - failed} already "
               f"readable by numpy 1.x and 2.x, {failed} failed", err=True)
    if failed:
        sys.exit(1)


@main.command("inspect")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option("--sheet", type=click.Path(dir_okay=False, path_type=Path),
              help="Contact sheet PNG (default: PATH/contact_sheet.png, or <stem>_sheet.png "
                   "next to a file).")
@click.option("--samples", default=4, show_default=True, type=int,
              help="Samples on the contact sheet (0: none).")
@click.option("--no-verify", is_flag=True, help="Check shard sizes only, not sha256.")
@click.option("--allow-foreign-shards", is_flag=True, help=FOREIGN_HELP)
def inspect_cmd(path, sheet, samples, no_verify, allow_foreign_shards):
    """Schema, counts and sha256 check of shards or an HDF5 file, plus a contact sheet."""
    from .drawing import write_sheet
    from .storage.check import inspect_path
    from .streaming.sheets import pair_sheet

    try:
        report = inspect_path(path, samples=samples, verify=not no_verify,
                              allow_foreign_shards=allow_foreign_shards)
    except (ValueError, FileNotFoundError) as e:
        raise click.UsageError(str(e)) from None
    for line in report.lines:
        click.echo(line)
    if report.samples:
        if sheet is None:
            sheet = path / "contact_sheet.png" if path.is_dir() else \
                path.with_name(f"{path.stem}_sheet.png")
        write_sheet(sheet, pair_sheet(report.samples))
        click.echo(f"contact sheet: {sheet}")
    for problem in report.problems:
        click.echo(f"PROBLEM: {problem}", err=True)
    click.echo("ok" if report.ok else f"{len(report.problems)} problem(s)")
    if not report.ok:
        sys.exit(1)


@main.command()
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Where the corpus tree, its manifest and its split lists go.")
@click.option("--debs", type=click.Path(file_okay=False, path_type=Path),
              help="Folder of the Debian packages (default: OUT/.debs; fetched with apt-get "
                   "download when absent).")
@click.option("--views", default=24, show_default=True, type=int,
              help="Views per object in the split lists (as vipc generate --views).")
@click.option("--test-only", is_flag=True,
              help="Only the test split, from the one package that holds it: the same bytes as "
                   "a full build's test split, without fetching the other packages.")
@click.option("--no-progress", is_flag=True)
def corpus(out, debs, views, test_only, no_progress):
    """Build the open real-mesh corpus: openly licensed models from Debian packages, in the
    ShapeNetCore v2 layout, with a fixed test split (docs/CORPUS.md).

    Then: vipc generate --meshes OUT --train-fraction 1 ... and vipc shard --split-lists
    train=OUT/splits/train_list.txt,... (docs/CORPUS.md gives the whole recipe).
    """
    from .generation.corpus import CorpusError, build_corpus

    try:
        build_corpus(out, debs, views=views, test_only=test_only, progress=not no_progress,
                     log=lambda m: click.echo(m, err=True))
    except CorpusError as e:
        raise click.ClickException(str(e)) from None


@main.command("corpus-sheets")
@click.argument("corpus_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("tree", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder of the sheets, one <category>.png each.")
@click.option("--cell", default=SHEET_CELL, show_default=True, type=click.IntRange(48, 512),
              help="Tile size in pixels.")
def corpus_sheets(corpus_dir, tree, out, cell):
    """Contact sheets of a corpus per category, from TREE (what vipc generate made of it): the
    picture on which the category table is reviewed."""
    from .generation.corpus import category_sheets

    for path in category_sheets(corpus_dir, tree, out, cell=cell):
        click.echo(path)


if __name__ == "__main__":
    main()
