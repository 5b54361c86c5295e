"""The ``ddso`` command line.

Each subcommand is a pair of functions: ``add_<name>_parser(subparsers)`` declares its arguments
and ``cmd_<name>(args) -> int`` runs it; :func:`build_parser` lists the subcommands. Errors that
ddso raises on purpose (:class:`~ddso.errors.DdsoError`) end the command with a one-line message
and exit status 1; usage errors exit with status 2 (argparse's convention); a bug caught in the
core (:class:`~ddso.errors.InternalError`) exits with status 3 and asks to be reported.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Sequence

from ddso.errors import DdsoError, InternalError, InvalidInput
from ddso.trajectory import Trajectory

_FORMATS = ("auto", "tum", "kitti")


# --------------------------------------------------------------------------------------------
# Text tables
# --------------------------------------------------------------------------------------------


def format_table(
    headers: Sequence[str], rows: Sequence[Sequence[Any]], indent: str = "  ", left_columns: int = 1
) -> str:
    """A plain-text table: the first ``left_columns`` columns left-aligned (labels), the others
    right-aligned, floats with 6 significant digits, ``None`` as ``-``."""

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.6g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.3e}"
        return str(v)

    text = [[cell(v) for v in row] for row in rows]
    widths = [max(len(str(h)), *(len(r[i]) for r in text)) if text else len(str(h)) for i, h in enumerate(headers)]

    def line(values: Sequence[str]) -> str:
        parts = [v.ljust(w) if i < left_columns else v.rjust(w) for i, (v, w) in enumerate(zip(values, widths))]
        return indent + "  ".join(parts).rstrip()

    return "\n".join([line([str(h) for h in headers]), *(line(r) for r in text)])


def format_eval_report(result: dict[str, Any]) -> str:
    """The text ``ddso eval`` prints for a result of :func:`ddso.evaluation.evaluate`."""
    kitti = result["kitti"]
    align = {"sim3": "Sim(3) alignment", "se3": "SE(3) alignment", "none": "no alignment"}[result["alignment"]]
    out = [
        f"{result['frames_compared']} frames compared (of {result['frames_estimate']} estimated, "
        f"{result['frames_groundtruth']} in the ground truth; paired by {result['association']}), "
        f"{align}, scale {result['alignment_scale']:.6g}",
        "",
    ]
    if kitti["lengths_source"] == "kitti":
        what = "segments of 100..800 m"
    elif kitti["lengths_source"] == "scaled":
        what = (
            f"ground-truth path only {kitti['path_length']:.4g} m long: segments of 0.1..0.8 × the "
            f"path length instead of 100..800 m"
        )
    else:
        what = "custom segment lengths"
    out.append(f"KITTI odometry error ({what}, first frames every {kitti['step']}; {kitti['segments']} segments)")
    t_err = "-" if result["t_err"] is None else f"{result['t_err']:.4f} %"
    r_err = "-" if result["r_err"] is None else f"{result['r_err']:.4f} deg/100m"
    out.append(f"  t_err  {t_err}")
    out.append(f"  r_err  {r_err}")
    out.append("")
    out.append(
        format_table(
            ["length [m]", "segments", "t_err [%]", "r_err [deg/100m]"],
            [[f"{row['length']:.4g}", row["segments"], row["t_err"], row["r_err"]] for row in kitti["per_length"]],
            left_columns=0,
        )
    )
    out.append("")
    ape, rpe = result["ape"], result["rpe"]
    out.append(
        f"APE and RPE w.r.t. {ape['pose_relation'].replace('_', ' ')} "
        f"(RPE delta {rpe['delta']:g} {rpe['delta_unit']}, {rpe['pairs']} pairs)"
    )
    stats = ["max", "mean", "median", "min", "rmse", "std", "sse"]
    out.append(
        format_table(
            ["", f"APE [{ape['unit']}]", f"RPE [{rpe['unit']}]"], [[s, ape[s], rpe[s]] for s in stats]
        )
    )
    if "initialized_at_frame" in result:
        out.append("")
        out.append(f"initialized at frame {result['initialized_at_frame']}, ICD {result['icd']}")
    return "\n".join(out)


def _json_safe(value: Any) -> Any:
    """Non-finite floats as None, so that the file is strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_json(data: dict[str, Any], path: str | Path) -> None:
    """Write ``data`` as indented strict JSON, atomically."""
    from ddso.io import atomic_write

    with atomic_write(path, "w") as f:
        f.write(json.dumps(_json_safe(data), indent=2, allow_nan=False) + "\n")


# --------------------------------------------------------------------------------------------
# ddso demo
# --------------------------------------------------------------------------------------------


def add_demo_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run plain DSO and DDSO on the bundled sequence and compare them",
        description=(
            "Track the bundled demo sequence (a synthetic street with a hard start: a turn, fast "
            "driving and exposure jumps right away) with plain DSO and with DDSO (the bundled "
            "TrajNet prior), print a comparison table and write plots (trajectories, error over "
            "time, point cloud) and each run's outputs into --out."
        ),
    )
    p.add_argument("--out", metavar="DIR", default="out", help="output folder (default: out)")
    add_mapping_argument(p, "concurrent")
    add_view_arguments(p, "the DDSO run (plain DSO's when no TrajNet model is installed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(handler=cmd_demo)


def add_view_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--view`` and ``--save-rrd``: the Rerun view (the optional ``viewer`` extra)."""
    p.add_argument("--view", action="store_true",
                   help=f"watch {what} in a Rerun viewer started for it (needs pip install 'ddso[viewer]')")
    p.add_argument("--save-rrd", metavar="FILE",
                   help=f"record {what} to a Rerun file instead, for machines without a display; open it with 'rerun FILE'")


def view_factory(args: argparse.Namespace) -> Any:
    """What ``run_sequence(view=...)`` takes for ``--view`` / ``--save-rrd``, or None."""
    if not (args.view or args.save_rrd):
        return None
    from ddso.viz import RerunView

    return lambda tracker: RerunView(tracker, spawn=args.view, save=args.save_rrd)


def cmd_demo(args: argparse.Namespace) -> int:
    from ddso.demo import run_demo

    run_demo(args.out, progress=not args.no_progress, mapping=args.mapping, view=view_factory(args))
    return 0


# --------------------------------------------------------------------------------------------
# ddso bench, ddso export-onnx
# --------------------------------------------------------------------------------------------


def add_bench_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "bench",
        help="compare DSO, DDSO and TrajNet alone on sequences with ground truth (the paper's tables)",
        description=(
            "Run plain DSO, DDSO (TrajNet prior) and TrajNet alone on each sequence and print the "
            "seed paper's comparisons: Table III (APE and RPE max/mean/min/rmse/std and ICD, DSO "
            "vs DDSO), Table IV (KITTI t_err and r_err of TrajNet, DSO and DDSO) and the speed of "
            "each run (fps, ms per stage including the prior). Saves bench.md and bench.json."
        ),
    )
    p.add_argument("sequences", nargs="*", help="sequences with ground truth (dataset folders)")
    p.add_argument(
        "--synthetic",
        type=int,
        default=0,
        metavar="N",
        help="also render and benchmark N sequences of the synthetic benchmark (hard starts: winding "
        "roads, fast driving, exposure jumps; and hand-held rooms; seeds 301+)",
    )
    p.add_argument("--frames", type=int, default=150, metavar="N", help="frames per synthetic sequence (default 150)")
    p.add_argument("--max-frames", type=int, metavar="N", help="benchmark only the first N frames of each sequence")
    p.add_argument("--model", metavar="ONNX", help="TrajNet model (default: the bundled one)")
    p.add_argument("--out", metavar="DIR", default="bench", help="output folder (default: bench)")
    add_mapping_argument(p, "sequential")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(handler=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    from ddso.bench import run_bench, synthetic_benchmark

    datasets = [open_input_sequence(s) for s in args.sequences]
    if args.synthetic > 0:
        datasets += synthetic_benchmark(args.synthetic, args.frames, progress=not args.no_progress)
    if not datasets:
        raise InvalidInput("give sequences to benchmark, or --synthetic N")
    run_bench(datasets, args.out, model=args.model, max_frames=args.max_frames, progress=not args.no_progress, mapping=args.mapping)
    return 0


def add_export_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "export-onnx",
        help="export a trained TrajNet checkpoint to ONNX (needs the train extra and the checkout)",
        description=(
            "Export the TrajNet of a training checkpoint (python -m training.train) to a "
            "self-contained ONNX file usable by ddso.priors.TrajNetPrior. Needs PyTorch "
            "(pip install -e '.[train]') and the repository's training/ folder (run it from the "
            "repository root)."
        ),
    )
    p.add_argument("checkpoint", help="checkpoint file (e.g. runs/shipped/checkpoints/last.pt)")
    p.add_argument("output", help="ONNX file to write")
    p.set_defaults(handler=cmd_export_onnx)


def cmd_export_onnx(args: argparse.Namespace) -> int:
    try:
        from training import export
    except ImportError as e:
        raise InvalidInput(
            f"export-onnx needs the training package of the ddso repository and PyTorch ({e}); run it "
            "from the repository root after pip install -e '.[train]'"
        ) from e
    export.main([args.checkpoint, args.output])
    return 0


# --------------------------------------------------------------------------------------------
# ddso eval
# --------------------------------------------------------------------------------------------


def load_input_trajectory(path: str | Path, format: str = "auto", timestamps: str | Path | None = None) -> Trajectory:
    """A trajectory file (``format`` ``auto``/``tum``/``kitti``; ``timestamps`` is used for
    KITTI-format files only, which carry none), or the ground truth of a dataset folder."""
    from ddso import io

    p = Path(path)
    if p.is_dir():
        from ddso.datasets import open_sequence

        dataset = open_sequence(p)
        if dataset.groundtruth is None:
            raise InvalidInput(f"{p} is a {type(dataset).__name__} without ground truth")
        return dataset.groundtruth
    fmt = io.trajectory_format(p) if format == "auto" else format
    fmt = fmt or "tum"
    return io.load_trajectory(p, format=fmt, timestamps=timestamps if fmt == "kitti" else None)


def add_eval_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "eval",
        help="compare an estimated trajectory with ground truth (KITTI t_err/r_err, APE, RPE)",
        description=(
            "Compare an estimated trajectory with ground truth: the KITTI odometry metric (t_err in "
            "%, r_err in deg/100 m, per segment length) and APE/RPE statistics computed by evo. "
            "Monocular estimates have an arbitrary scale, so they are aligned by a 7-DoF "
            "similarity (Umeyama) first unless --align says otherwise."
        ),
        epilog=(
            "Trajectory files: TUM ('t tx ty tz qx qy qz qw', camera-to-world) or KITTI (12 numbers "
            "per frame, a 3x4 camera-to-world matrix; NaN rows for frames without a pose), told "
            "apart by their column count. Poses are paired by timestamp or frame index, whichever "
            "pairs more (see --association)."
        ),
    )
    p.add_argument("estimate", help="estimated trajectory file (TUM or KITTI format)")
    p.add_argument(
        "groundtruth",
        help="ground-truth trajectory file (TUM or KITTI format), or a dataset folder whose ground truth to use",
    )
    p.add_argument(
        "--align",
        choices=("sim3", "se3", "none"),
        default="sim3",
        help="alignment of the estimate to the ground truth before comparing: sim3 = rotation, "
        "translation and scale (default, for monocular estimates), se3 = rotation and translation, "
        "none = as is",
    )
    p.add_argument("--format-est", choices=_FORMATS, default="auto", help="format of ESTIMATE (default: auto, by column count)")
    p.add_argument("--format-gt", choices=_FORMATS, default="auto", help="format of GROUNDTRUTH (default: auto, by column count)")
    p.add_argument(
        "--timestamps",
        metavar="TIMES_TXT",
        help="timestamps (one per line) for KITTI-format inputs, which carry none; without it their "
        "timestamps are the frame numbers 0, 1, 2, ...",
    )
    p.add_argument(
        "--association",
        choices=("auto", "timestamp", "index"),
        default="auto",
        help="how poses are paired: by nearest timestamp, by frame index (row number of KITTI files), "
        "or auto (default): whichever pairs more",
    )
    p.add_argument(
        "--max-diff",
        type=float,
        default=0.01,
        metavar="SECONDS",
        help="largest timestamp difference for pairing poses by time (default 0.01, as evo)",
    )
    p.add_argument("--rpe-delta", type=int, default=1, metavar="FRAMES", help="RPE between poses this many frames apart (default 1)")
    p.add_argument(
        "--pose-relation",
        default="translation_part",
        choices=("translation_part", "rotation_angle_deg", "rotation_angle_rad", "rotation_part", "full_transformation", "point_distance"),
        help="the part of the pose error that APE/RPE measure (evo's PoseRelation; default translation_part, in metres)",
    )
    p.add_argument("--json", metavar="OUT.json", help="also write all numbers to this JSON file")
    p.add_argument("--plot", metavar="OUT.png", help="also draw the aligned estimate and the ground truth (top view, x-z)")
    p.set_defaults(handler=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    """``ddso eval``: print the metrics, write JSON and a plot when asked."""
    from ddso import evaluation

    estimate = load_input_trajectory(args.estimate, args.format_est, args.timestamps)
    groundtruth = load_input_trajectory(args.groundtruth, args.format_gt, args.timestamps)
    result = evaluation.evaluate(
        estimate,
        groundtruth,
        align=args.align,
        by=args.association,
        max_diff=args.max_diff,
        rpe_delta=args.rpe_delta,
        pose_relation=args.pose_relation,
    )
    print(format_eval_report(result))
    if args.json:
        write_json({"estimate": str(args.estimate), "groundtruth": str(args.groundtruth), **result}, args.json)
    if args.plot:
        from ddso.plot import plot_trajectories

        aligned = evaluation.align(estimate, groundtruth, args.align, args.association, args.max_diff)
        plot_trajectories(
            {Path(args.estimate).stem or "estimate": aligned},
            groundtruth,
            args.plot,
            title=f"{Path(args.estimate).name} ({args.align} aligned)",
        )
    return 0


# --------------------------------------------------------------------------------------------
# ddso run
# --------------------------------------------------------------------------------------------


def parse_settings(pairs: Sequence[str] | None) -> dict[str, Any]:
    """``["huber_threshold=7", "tracker_iterations=[5,5,10,20,20]"]`` → a settings dict (values
    parsed as JSON where they parse, else kept as strings)."""
    out: dict[str, Any] = {}
    for item in pairs or []:
        if "=" not in item:
            raise InvalidInput(f"--set expects NAME=VALUE, got {item!r}")
        name, value = item.split("=", 1)
        try:
            out[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[name.strip()] = value
    return out


def add_mapping_argument(p: argparse.ArgumentParser, default: str) -> None:
    """The ``--mapping`` option, with the subcommand's default."""
    p.add_argument(
        "--mapping",
        choices=("concurrent", "sequential"),
        default=default,
        help=f"concurrent: window optimization and marginalization on a mapping thread while the next frames are "
        f"tracked (faster on two or more cores); sequential: everything in order, bit-identical between runs "
        f"(default: {default})",
    )


def add_run_parser(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run",
        help="track a sequence and write its trajectory, keyframes, point cloud and metrics",
        description=(
            "Track a sequence (a KITTI-layout folder, a TUM RGB-D folder, an EuRoC MAV folder, a TUM monoVO folder, "
            "an image folder with a calibration file, a video, or live input with --camera-device) and write "
            "trajectory.txt, keyframes.txt, points.ply, "
            "run.json, log.txt, trajectory.png and, when the sequence has ground truth, "
            "metrics.json into DIR. The trajectory is written as frames are tracked; Ctrl-C ends the run "
            "and still writes every output."
        ),
    )
    p.add_argument("sequence", nargs="?", help="the sequence: a dataset folder or a video file (or --camera-device)")
    p.add_argument(
        "--camera-device",
        metavar="SOURCE",
        help="track live input instead of a sequence: an OpenCV camera index (0), a stream URL, or a video file "
        "replayed at its frame rate. Needs --calibration. Frames arrive with clock timestamps; when tracking falls "
        "behind, the newest frame is taken and those in between are skipped (counted in run.json). Ctrl-C ends the "
        "run and writes every output",
    )
    p.add_argument(
        "--prior",
        choices=("trajnet", "constant-motion", "none"),
        default="trajnet",
        help="pose prior for initialization and tracking: trajnet (the learned TrajNet: DDSO, "
        "default), constant-motion (DSO's motion model as an explicit prior), none (plain DSO)",
    )
    p.add_argument("--model", metavar="ONNX", help="TrajNet model for --prior trajnet (default: the bundled one)")
    p.add_argument("--out", metavar="DIR", required=True, help="output folder (created if needed)")
    p.add_argument(
        "--format",
        choices=("tum", "kitti"),
        default="tum",
        help="trajectory.txt format: tum (default; one row per frame with a pose, input timestamps) "
        "or kitti (one 3x4 row per input frame, NaN rows for frames without a pose)",
    )
    p.add_argument("--max-frames", type=int, metavar="N", help="track only the first N frames")
    p.add_argument("--camera", default=None, help="KITTI layout: which camera folder (image_0 .. image_3)")
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="image folders, TUM RGB-D and monoVO folders, videos: the calibration file (intrinsics and optional lens "
        "distortion, rectified on the fly: RadTan, FOV, equidistant; formats in "
        "ddso.datasets.calibration); default: calib.txt/camera.txt/calibration.txt beside the images",
    )
    p.add_argument("--no-crop", action="store_true", help="do not crop images to a pyramid-friendly size")
    p.add_argument("--colmap", metavar="DIR",
                   help="also write a COLMAP text model (cameras.txt, images.txt with every keyframe's pose and 2-D "
                   "observations, points3D.txt with the map and its tracks) and the keyframe images into DIR")
    p.add_argument("--nerfstudio", metavar="DIR",
                   help="also write nerfstudio's transforms.json, sparse_pc.ply and the keyframe images into DIR")
    add_view_arguments(p, "the run")
    p.add_argument(
        "--no-photometric",
        action="store_true",
        help="ignore the sequence's photometric calibration (pcalib.txt, vignette.png) and exposure times",
    )
    p.add_argument(
        "--vignette",
        metavar="PNG",
        help="track under this vignette instead of the sequence's (an image of the tracked frames' size, e.g. an "
        "earlier run's vignette_estimated.png from --refine)",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="change a tracker setting (repeatable), e.g. --set active_points=1500; see "
        "ddso.Settings.fields() for the list",
    )
    add_mapping_argument(p, "concurrent")
    p.add_argument(
        "--loops",
        action="store_true",
        help="loop closure: recognize places revisited after the window forgot them (binary descriptors of "
        "each keyframe's map points, checked by a 3D-3D similarity and a photometric test) and correct the "
        "trajectory, keyframes and point cloud with a Sim(3) pose graph; run.json lists the loops. Off by default",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="after the run, a global photometric bundle adjustment over every keyframe and the map's points "
        "(sparse reduced camera system); writes trajectory_refined.txt, keyframes_refined.txt and "
        "points_refined.ply beside the online outputs, the energy per iteration in run.json. Keeps each "
        "keyframe's image during the run (2 bytes per pixel). Without a calibrated vignette (the sequence's vignette.png), "
        "a radial vignetting is first estimated from the map, divided out and written as vignette_estimated.png",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(handler=cmd_run)


def open_input_sequence(path: str | Path, camera: str | None = None, crop: bool = True,
                        calibration: str | Path | None = None) -> Any:
    """Open a sequence for ``ddso run``."""
    from ddso.datasets import open_sequence, sequence_kind

    kwargs: dict[str, Any] = {"crop": crop}
    kind = sequence_kind(path)
    if camera is not None:
        if kind != "kitti":
            raise InvalidInput(f"--camera picks a KITTI camera folder, but {path} is not in the KITTI layout")
        kwargs["camera"] = camera
    if calibration is not None:
        if kind == "kitti":
            raise InvalidInput(f"{path} is in the KITTI layout, whose calib.txt is used; --calibration is for other sequences")
        kwargs["calibration"] = Path(calibration).resolve()
    return open_sequence(path, **kwargs)


def cmd_run(args: argparse.Namespace) -> int:
    """``ddso run``: track a sequence, write the outputs, print a short summary."""
    from ddso.runner import make_prior, run_sequence

    if args.camera_device is not None:
        if args.sequence is not None:
            raise InvalidInput("give a sequence or --camera-device, not both")
        if args.calibration is None:
            raise InvalidInput("--camera-device needs --calibration FILE: a live camera has no calibration of its own")
        from ddso.datasets.live import LiveCamera

        dataset = LiveCamera(args.camera_device, calibration=Path(args.calibration).resolve(), crop=not args.no_crop)
    elif args.sequence is None:
        raise InvalidInput("give a sequence (a folder or a video) or --camera-device SOURCE")
    else:
        dataset = open_input_sequence(args.sequence, args.camera, crop=not args.no_crop, calibration=args.calibration)
    prior = make_prior(args.prior, dataset.camera, args.model)
    summary = run_sequence(
        dataset,
        args.out,
        prior=prior,
        prior_name=args.prior,
        settings=parse_settings(args.set),
        format=args.format,
        max_frames=args.max_frames,
        progress=not args.no_progress,
        photometric=not args.no_photometric,
        mapping=args.mapping,
        colmap=args.colmap,
        nerfstudio=args.nerfstudio,
        view=view_factory(args),
        loops=args.loops,
        refine=args.refine,
        vignette=args.vignette,
    )
    run = summary.run
    print(
        f"{run['frames']} frames, {run['frames_with_pose']} with a pose, initialized at frame "
        f"{run['initialized_at_frame']}, {run['lost_events']} tracking losses, {run['keyframes']} keyframes, "
        f"{run['fps']:.1f} frames/s"
        + (f", {run['live']['skipped']} live frames skipped" if "live" in run else "")
        + (f", {len(run['loops'])} loops closed" if "loops" in run else "")
        + (" (interrupted)" if run["interrupted"] else "")
    )
    if summary.metrics is not None and "t_err" in summary.metrics:
        m = summary.metrics
        t_err = "-" if m.get("t_err") is None else f"{m['t_err']:.3f} %"
        print(f"t_err {t_err}, APE rmse {m['ape']['rmse']:.4g} (Sim(3) aligned)")
        r = m.get("refined")
        if r is not None and "ape" in r:
            print(f"refined: t_err {'-' if r.get('t_err') is None else format(r['t_err'], '.3f') + ' %'}, "
                  f"APE rmse {r['ape']['rmse']:.4g}")
    if "refinement" in run:
        ref = run["refinement"]
        print(f"refinement: {ref['iterations']} iterations over {ref['keyframes']} keyframes and {ref['points']} points "
              f"in {ref['seconds']:.1f} s, photometric energy {ref['initial_photometric_energy']:.4g} -> "
              f"{ref['final_photometric_energy']:.4g}"
              + ("" if ref.get("vignetting_at_corner") is None else f", estimated vignetting {ref['vignetting_at_corner']:.3f} at the corner"))
    print(f"outputs in {args.out}")
    return 0


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``ddso`` argument parser with all subcommands."""
    from ddso import __version__

    parser = argparse.ArgumentParser(
        prog="ddso",
        description="Deep Direct Sparse Odometry: monocular visual odometry with learned pose priors.",
    )
    parser.add_argument("--version", action="version", version=f"ddso {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Further subcommands (run, demo, bench, export-onnx) register here the same way.
    add_demo_parser(subparsers)
    add_run_parser(subparsers)
    add_eval_parser(subparsers)
    add_bench_parser(subparsers)
    add_export_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``ddso`` command with ``argv`` (default: ``sys.argv[1:]``); returns the exit
    status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except DdsoError as e:
        print(f"ddso {args.command}: error: {e}", file=sys.stderr)
        return 1
    except InternalError as e:
        print(f"ddso {args.command}: {e}", file=sys.stderr)
        return 3


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
