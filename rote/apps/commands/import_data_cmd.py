"""`rote import`: other datasets' layouts into rote's (poses/, traversals.json, KITTI labels)."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import",
        help="import Lyft, nuScenes, Ithaca365 or KITTI-odometry drives into rote's layout",
        description="Read a dataset in FORMAT from SRC and write it to DST in rote's layout (KITTI object layout "
        "plus poses/ and traversals.json, one traversal per drive), ready for `rote ppscore` and "
        "`rote refine`. Point files are linked where they already are rote's format (--copy copies). "
        "Resumable: rerunning the same command completes an interrupted import. "
        "Details per format: docs/data-import.md.",
    )
    _add_input_output_options(p)
    _add_run_options(p)
    _add_lyft_kitti_options(p)
    _add_kitti_odometry_options(p)
    _add_table_options(p)
    p.set_defaults(func=run)


def _add_input_output_options(p) -> None:
    """What to import, from where to where, and how labels and PP-scores are taken in."""
    p.add_argument("format", choices=("lyft-kitti", "kitti-odometry", "nuscenes", "lyft", "ithaca365"))
    p.add_argument("src", help="the dataset's folder")
    p.add_argument("--out", required=True, help="output folder (rote's layout)")
    p.add_argument("--copy", action="store_true", help="copy point files instead of linking them")
    p.add_argument(
        "--skip-bad",
        action="store_true",
        help="leave out scans with a defective file (listed in DST/import_skipped.json) instead of stopping",
    )
    p.add_argument(
        "--class-map",
        metavar="FILE",
        default=None,
        help='JSON {"source name": "KITTI name" or null} (glob patterns allowed, "*" for the rest); '
        "default: Car / Pedestrian / Cyclist, other vehicles DontCare",
    )
    p.add_argument(
        "--ppscores",
        metavar="DIR",
        default=None,
        help="PP-score files of the authors' code to take in (NNNNNN.npy for lyft-kitti, "
        "<sample_token>.npy for the table formats): stored as DST/ppscore_authors/",
    )


def _add_run_options(p) -> None:
    """Where the scans are written (threads or Ray) and the progress output."""
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="scans written in parallel: threads (default 1), or with --backend ray Ray workers "
        "(default: the cluster's CPUs)",
    )
    p.add_argument(
        "--backend",
        choices=("serial", "thread", "ray"),
        default=None,
        help="where the scans are written: threads of this process (thread, the default with --workers "
        "above 1; serial for one) or a Ray cluster (ray, see --address; its nodes must see SRC and "
        "--out at the same paths)",
    )
    p.add_argument(
        "--address",
        default=None,
        help="with --backend ray: the cluster to join (auto, HOST:PORT or ray://HOST:10001); default: "
        "a local Ray instance for this run",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_lyft_kitti_options(p) -> None:
    """The options of lyft-kitti only."""
    g = p.add_argument_group("lyft-kitti")
    g.add_argument(
        "--track-list",
        metavar="FILE",
        default=None,
        help="the traversals: a pickle (the authors' lyft_2019_train_sample_tracks.pkl) or JSON list of "
        "lists of frame numbers, one list per drive in driving order",
    )
    g.add_argument(
        "--idx-info",
        metavar="FILE",
        default=None,
        help="the authors' idx-info pickle (neighbour scans per frame): stored as DST/neighbours.json",
    )
    g.add_argument(
        "--kitti2nu", action="store_true", help="MODEST's nuScenes variant (LiDAR turned by 90 degrees, not 180)"
    )
    g.add_argument(
        "--labels",
        default="label_2",
        help="label folder under training/ (default label_2; label_2_full_range for every box)",
    )


def _add_kitti_odometry_options(p) -> None:
    """The options of kitti-odometry only."""
    g = p.add_argument_group("kitti-odometry")
    g.add_argument("--sequences", default=None, help="comma-separated sequence names (default: all)")
    g.add_argument(
        "--poses-frame",
        choices=("camera", "lidar"),
        default="camera",
        help="the poses are camera 0 -> world (KITTI, default) or LiDAR -> world",
    )
    g.add_argument(
        "--align",
        choices=("none", "icp"),
        default="none",
        help="icp: register each sequence to the first with Open3D's ICP (for sequences whose poses "
        "each start at the identity)",
    )
    g.add_argument(
        "--min-overlap",
        type=float,
        default=0.5,
        help="refuse sequences with fewer of their scans within 3 m of another sequence (default 0.5)",
    )


def _add_table_options(p) -> None:
    """The options of the table formats (nuscenes, lyft, ithaca365)."""
    g = p.add_argument_group("nuscenes / lyft / ithaca365")
    g.add_argument(
        "--tables",
        metavar="DIR",
        default=None,
        help="folder of the JSON tables (default: found under SRC, e.g. SRC/v1.0-trainval or SRC/train_data)",
    )
    g.add_argument("--sweeps", action="store_true", help="every LIDAR_TOP sweep, not only the keyframes")
    g.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")


def run(args) -> int:
    from rote.data.importers import format_result, import_dataset

    if args.address and args.backend != "ray":
        raise ValueError("--address is the Ray cluster to join: give it with --backend ray")
    common = {
        "copy": args.copy,
        "skip_bad": args.skip_bad,
        "progress": not args.no_progress,
        "workers": args.workers,
        "backend": args.backend,
        "backend_options": {"address": args.address} if args.address else None,
    }
    if args.format == "lyft-kitti":
        opts = {
            "track_list": args.track_list,
            "idx_info": args.idx_info,
            "kitti2nu": args.kitti2nu,
            "class_map": args.class_map,
            "labels": args.labels,
            "ppscores": args.ppscores,
        }
    elif args.format == "kitti-odometry":
        if args.ppscores or args.class_map:
            raise ValueError("kitti-odometry takes no --ppscores or --class-map (it has no labels)")
        opts = {
            "sequences": args.sequences.split(",") if args.sequences else None,
            "poses_frame": args.poses_frame,
            "align": args.align,
            "min_overlap": args.min_overlap,
        }
    else:
        opts = {
            "tables": args.tables,
            "sweeps": args.sweeps,
            "class_map": args.class_map,
            "scenes": args.scenes.split(",") if args.scenes else None,
            "ppscores": args.ppscores,
        }
    if args.format != "lyft-kitti":
        for flag in ("track_list", "idx_info"):
            if getattr(args, flag):
                raise ValueError(f"--{flag.replace('_', '-')} is an option of lyft-kitti only")
    res = import_dataset(args.format, args.src, args.out, **opts, **common)
    print(format_result(res))
    return 0
