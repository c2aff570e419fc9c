"""The ``timelapse-velocity`` command: parse arguments, call the pipeline, print summaries.

Exit codes: 0 success, 1 a known error (bad input, registration failure, lock held...),
2 usage error (argparse), 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from . import __version__
from .errors import TimelapseVelocityError

# The commands import what they run (pipeline, config, checks, sample, execution, tqdm)
# inside their functions: those pull in numpy, pandas, OpenCV..., and ``--help`` stays fast.


def _progress_factory(quiet: bool):
    if quiet:
        from .pipeline import NullProgress

        return NullProgress
    from tqdm.auto import tqdm

    def factory(desc: str = "", total=None):
        return tqdm(
            desc=desc, total=total, unit="step", leave=False, file=sys.stderr, dynamic_ncols=True
        )

    return factory


def _setup_logging(verbose: int, quiet: bool):
    level = (
        logging.WARNING
        if quiet
        else (logging.DEBUG if verbose > 1 else logging.INFO if verbose == 1 else logging.WARNING)
    )
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    logging.captureWarnings(True)


def cmd_run(args) -> int:
    from .config import load_project
    from .pipeline import run, run_summary

    project = load_project(args.project)
    stages = args.only.split(",") if args.only else None
    results = run(
        project,
        stages=stages,
        until=args.until,
        force=args.force,
        progress=_progress_factory(args.quiet),
        scheduler=args.scheduler,
        workers=args.workers,
        threads=args.threads,
    )
    if not args.quiet:
        for r in results:
            print(
                f"{r.name:13s} {'ran' if r.ran else 'up to date'}"
                + (f" ({r.seconds:.1f} s)" if r.ran else "")
            )
        print(format_summary(run_summary(project)))
        print(f"outputs in {project.output_dir}")
    return 0


def format_summary(states: dict) -> str:
    """Human-readable key numbers of a run."""
    lines = []
    reg = states.get("register", {})
    if reg.get("image_plane"):
        lines.append("image-plane mode (no point cloud): pixel tracks and px/day only")
    elif reg.get("camera_source") == "given":
        lines.append(f"camera: given ({reg.get('camera_file')}), not registered")
    elif reg:
        lines.append(
            f"registration: RMSE {reg.get('rmse_px', float('nan')):.2f} px, "
            f"{reg.get('n_inliers')} inliers of {reg.get('n_matches')} matches "
            f"({reg.get('matcher')})"
        )
        held = reg.get("heldout_px") or {}
        if held:

            def num(v):
                return float("nan") if v is None else float(v)

            lines.append(
                f"registration held-out error: {num(held.get('median')):.2f} px "
                f"median, {num(held.get('p95')):.2f} px p95; coverage "
                f"{num(reg.get('coverage')):.0%}; {reg.get('iterations')} "
                f"iterations{'' if reg.get('converged') else ' (not converged)'}"
            )
        for w in reg.get("warnings") or []:
            lines.append(f"registration warning: {w}")
    if reg.get("n_points_read", 0) > reg.get("n_points_cloud", 0):
        lines.append(
            f"point cloud: {reg['n_points_cloud']} of {reg['n_points_read']} points "
            "kept (pointcloud.max_points)"
        )
    kin = states.get("kinematics", {})
    if kin.get("image_plane") and kin.get("median_grid_v_px_per_day") is not None:
        lines.append(
            f"image velocity: median {kin['median_grid_v_px_per_day']:.3f} px/day, "
            f"p95 {kin['p95_grid_v_px_per_day']:.3f} px/day (grid)"
        )
    elif kin:
        med, lod = kin.get("median_moving_v3d_m_per_day"), kin.get("lod_m_per_day")
        if med is not None:
            lines.append(f"moving zone: median 3D velocity {med:.3f} m/day")
        if lod is not None:
            lines.append(f"stable zone: LoD {lod:.4f} m/day ({kin.get('lod_rule')})")
    fr = states.get("frames", {})
    if fr.get("skipped"):
        lines.append(
            f"skipped frames: {len(fr['skipped'])} "
            + "; ".join(f"{s['file']}: {s['reason']}" for s in fr["skipped"][:5])
        )
    val = states.get("validate", {})
    if val.get("n_points"):
        lines.append(
            f"validation: {val['n_points']} survey points, MAE of displacement "
            f"difference {val.get('mae_diff_total_m', float('nan')):.3f} m"
        )
    return "\n".join(lines)


def cmd_check(args) -> int:
    from .checks import check_project

    report = check_project(args.project)
    for line in report.lines:
        print(line)
    if report.errors:
        for e in report.errors:
            print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


def cmd_sample(args) -> int:
    from .sample.scene import make_scene

    info = make_scene(Path(args.dir), seed=args.seed)
    if not args.quiet:
        print(f"sample scene written to {args.dir}")
        if isinstance(info, dict):
            for k in ("n_frames", "true_median_moving_v3d_m_per_day"):
                if k in info:
                    print(f"  {k}: {info[k]}")
    return 0


def cmd_demo(args) -> int:
    from .sample.demo import run_demo

    res = run_demo(
        Path(args.dir) if args.dir else None,
        force=args.force,
        progress=_progress_factory(args.quiet),
    )
    print(res["text"])
    return 0 if res["ok"] else 1


def cmd_status(args) -> int:
    from .config import load_project
    from .pipeline import status

    for k, v in status(load_project(args.project, check_files=False)).items():
        print(f"{k:13s} {v}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="timelapse-velocity",
        description="Surface velocities from one fixed time-lapse webcam (LV95, m/day).",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    common.add_argument("-q", "--quiet", action="store_true", help="only errors")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", parents=[common], help="run the pipeline of a project")
    r.add_argument("project", help="project.toml")
    r.add_argument("--until", metavar="STAGE", help="stop after this stage")
    r.add_argument("--only", metavar="STAGES", help="comma-separated stages to run")
    r.add_argument("--force", action="store_true", help="rerun stages even when up to date")
    r.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run batches on this dask.distributed scheduler (tcp://host:8786); "
        "overrides [compute] scheduler",
    )
    r.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="local worker processes (overrides [compute] workers)",
    )
    r.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="batches tracked at once in this process when workers is 1, 0: one "
        "per core (overrides [compute] threads)",
    )
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check", parents=[common], help="validate a project's inputs")
    c.add_argument("project")
    c.set_defaults(func=cmd_check)

    s = sub.add_parser("sample", parents=[common], help="write the synthetic sample scene")
    s.add_argument("dir")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_sample)

    d = sub.add_parser(
        "demo", parents=[common], help="run the sample scene and compare the results with its truth"
    )
    d.add_argument("dir", nargs="?", help="scene folder (default: the bundled sample_data)")
    d.add_argument("--force", action="store_true")
    d.set_defaults(func=cmd_demo)

    st = sub.add_parser("status", parents=[common], help="which stages are done / stale")
    st.add_argument("project")
    st.set_defaults(func=cmd_status)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose, args.quiet)
    from .execution import tune_allocator

    tune_allocator()
    try:
        return args.func(args)
    except TimelapseVelocityError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; run again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
