"""The resume journal of `vipc shard`: ``<split>.progress.jsonl`` beside the shards.

Its first line holds the run's options (``{"config": ...}``), then one line per finished shard:
its manifest record plus ``objects`` ([start, stop): the split's objects it covers) and its
``failures``, appended and fsynced once the shard is in place (and uploaded). A rerun with the
same options keeps the shards listed there that are still on disk with their size, in order,
and goes on with the next object; the journal is removed once the split's manifest is written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .. import layout


def check_options(path: Path, record: dict, options: dict) -> None:
    """Refuse to go on with ``path`` (a manifest or journal whose ``record`` holds the options it
    was written with as ``config``) under other ``options`` (``ShardConfig.to_json()``).

    Raises:
        ValueError: naming the options that differ.
    """
    old = record.get("config", {})
    if old != options:
        diff = sorted(k for k in set(options) | set(old) if old.get(k) != options.get(k))
        raise ValueError(f"{path} was written with other options ({', '.join(diff)} differ); "
                         f"use another --out or the same options")


def finished_shards(path: Path, options: dict, out: Path, log) -> list[dict]:
    """Finished shards of an interrupted run, in order, each still in ``out`` with its size
    (the first one missing or changed ends the list: ``log`` says so)."""
    if not path.is_file():
        return []
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    if not lines:
        return []
    check_options(path, lines[0], options)
    kept = []
    for rec in lines[1:]:
        p = out / rec["url"]
        if not p.is_file() or p.stat().st_size != rec["bytes"] or \
                rec["objects"][0] != (kept[-1]["objects"][1] if kept else 0):
            log(f"resume: {p.name} missing or changed; rewriting from there")
            break
        kept.append(rec)
    return kept


class Journal:
    """Appends finished-shard records to ``<split>.progress.jsonl``, started anew (atomically)
    with the options and the shards ``kept`` from an earlier run."""

    def __init__(self, path: Path, options: dict, kept: list):
        self.path = path
        lines = [json.dumps({"config": options})] + [json.dumps(r) for r in kept]
        layout.atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())

    def add(self, record: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
