"""`vipc`: the command line of vipcdata; a thin layer over the library."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from . import layout, procedural
from .cameras import CameraSampling


def _range(text: str, name: str) -> tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(","))
    except ValueError:
        raise click.BadParameter(f"expected LOW,HIGH, got {text!r}", param_hint=name) from None
    return low, high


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
              type=click.Choice(["samples", "depth"]))
@click.option("--background", default="transparent", show_default=True,
              type=click.Choice(["transparent", "black"]))
@click.option("--train-fraction", default=0.8, show_default=True, type=float)
@click.option("--azimuth", default="0,360", show_default=True, help="Degrees, LOW,HIGH.")
@click.option("--elevation", default="25,30", show_default=True, help="Degrees, LOW,HIGH.")
@click.option("--distance-ratio", default="0.65,0.95", show_default=True, help="LOW,HIGH.")
@click.option("--fov", default=CameraSampling().fov_deg, show_default=True, type=float,
              help="Horizontal field of view, degrees.")
@click.option("--save-meshes", is_flag=True, help="Also write normalised meshes as PLY.")
@click.option("--preview", "preview_count", default=0, type=int,
              help="Write a contact sheet of the first N objects to OUT/preview.png.")
@click.option("--no-progress", is_flag=True)
def generate(meshes, procedural_spec, category, out, workers, views, size, points,
             complete_points, seed, limit, partial_method, background, train_fraction, azimuth,
             elevation, distance_ratio, fov, save_meshes, preview_count, no_progress):
    """Render views, build partial and complete clouds, write a ShapeNet-ViPC tree."""
    from .generate import GenerateConfig, generate as run, mesh_tasks, procedural_tasks
    from .meshes import MeshError, find_meshes

    if bool(meshes) == bool(procedural_spec):
        raise click.UsageError("give exactly one of --meshes or --procedural")
    try:
        sampling = CameraSampling(azimuth_deg=_range(azimuth, "--azimuth"),
                                  elevation_deg=_range(elevation, "--elevation"),
                                  distance_ratio=_range(distance_ratio, "--distance-ratio"),
                                  fov_deg=fov)
        cfg = GenerateConfig(views=views, size=size, points=points,
                             complete_points=complete_points, seed=seed,
                             partial_method=partial_method, background=background,
                             train_fraction=train_fraction, save_meshes=save_meshes,
                             sampling=sampling)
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
    try:
        summary = run(tasks, out, cfg, workers=workers, progress=not no_progress)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    if preview_count > 0:
        _write_preview(out, layout.complete_objects(out)[:preview_count], out / "preview.png")
    if summary.done + summary.skipped == 0:
        sys.exit(1)


def _write_preview(root: Path, keys, path: Path, views: int = 6) -> None:
    from .preview import dataset_sheet, write_sheet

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
              help="Objects shown when TARGET is a dataset root.")
def preview(target, out, views, objects):
    """Contact sheet of DIR/OBJECT (a model folder in any of the trees) or of a dataset root."""
    target = target.resolve()
    if (target / layout.VIEW_DIR).is_dir():
        root, keys = target, layout.complete_objects(target)[:objects]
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


if __name__ == "__main__":
    main()
