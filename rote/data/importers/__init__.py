"""Importers: other datasets' layouts -> rote's (KITTI object layout plus
``poses/`` and ``traversals.json``), so that ``rote ppscore`` and ``rote
refine`` run on them. ``rote import FORMAT SRC --out DST`` is the command
line; :func:`import_dataset` the same in Python.

Formats (one module each; reading needs only JSON and numpy):

* ``lyft-kitti`` -- Lyft in the MODEST / Rote-DA KITTI conversion plus its
  track list (:mod:`.lyft_kitti`);
* ``kitti-odometry`` -- ``sequences/NN/{velodyne,calib.txt,poses.txt}``,
  one sequence per traversal (:mod:`.kitti_odometry`);
* ``nuscenes``, ``lyft``, ``ithaca365`` -- the nuScenes-style JSON tables
  (:mod:`.tables`).

See docs/data-import.md for each format's details.
"""

from __future__ import annotations

import importlib

from rote.data.importers.base import (
    BadScanError,
    ClassMap,
    ImportDataError,
    ImportResult,
    ScanRecord,
    format_result,
    read_neighbours,
    write_layout,
    write_neighbours,
)

# format -> (module, function)
FORMATS = {
    "lyft-kitti": ("lyft_kitti", "import_lyft_kitti"),
    "kitti-odometry": ("kitti_odometry", "import_kitti_odometry"),
    "nuscenes": ("tables", "import_nuscenes"),
    "lyft": ("tables", "import_lyft"),
    "ithaca365": ("tables", "import_ithaca365"),
}


def importer(fmt: str):
    """The import function of a format."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown import format {fmt!r}; choose one of {', '.join(FORMATS)}")
    module, fn = FORMATS[fmt]
    return getattr(importlib.import_module(f"{__name__}.{module}"), fn)


def import_dataset(fmt: str, src, out, **options) -> ImportResult:
    """Import dataset `src` in format `fmt` into rote's layout at `out`;
    `options` are the format's keyword arguments (see its module)."""
    return importer(fmt)(src, out, **options)


__all__ = [
    "FORMATS",
    "BadScanError",
    "ClassMap",
    "ImportDataError",
    "ImportResult",
    "ScanRecord",
    "format_result",
    "import_dataset",
    "importer",
    "read_neighbours",
    "write_layout",
    "write_neighbours",
]
