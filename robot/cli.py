"""``robot``: the one command. ``main(argv) -> int``; bad input exits 2 with one line."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from robot.errors import UsageError

log = logging.getLogger("robot")

#: ``robot eval MODEL``: each in ``robot.eval.<MODEL>`` with ``evaluate(args) -> dict`` and
#: ``format_result(dict) -> str``
EVAL_MODELS: tuple[str, ...] = ("place", "classifier", "segment", "position", "detector")
#: ``robot eval STAGE`` beside the models, the same way: the objects task's tracker on a drive
EVAL_MODULES: tuple[str, ...] = (*EVAL_MODELS, "tracking", "localize")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, status 2, like every other usage error
        raise UsageError(message)


def _positive_float(name: str):  # type: ignore[no-untyped-def]
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"`{name}` must be a number; got {text!r}") from None
        return value

    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="robot", description="Visual indoor navigation firmware for a Raspberry Pi 4 robot.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sim = sub.add_parser("sim", help="drive the simulated robot on a world (virtual time)")
    sim.add_argument("--world", default="office", help="bundled world name, generated:N or path to a world TOML (default: office)")
    sim.add_argument("--duration", type=_positive_float("--duration"), default=60.0, help="sim seconds (default 60)")
    sim.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sim.add_argument("--out", type=Path, default=None, help="run folder (default runs/<UTC time>-<world>)")
    sim.add_argument(
        "--device-speed", default="1", help="'1' (this machine), 'pi4' (documented preset) or a slow-down factor"
    )
    sim.add_argument("--realtime", action="store_true", help="pace the virtual clock at wall-clock speed")
    sim.add_argument(
        "--charge", choices=("model", "measured"), default="model",
        help="charge compute from the cost model (reproducible, default) or from measured wall time",
    )
    sim.add_argument(
        "--config", type=Path, action="append", default=None, help="config TOML over the defaults (repeatable, layered)"
    )
    sim.add_argument(
        "--fault", action="append", default=[], metavar="NAME@START[:END]",
        help="inject a fault, e.g. camera_black@10:12, sonar_no_echo@5, kill:path@8, slow:path@3:6",
    )
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--no-progress", action="store_true", help="no progress line")
    sim.add_argument("--json", action="store_true", help="print summary.json to stdout")

    ev = sub.add_parser("eval", help="measure a perception stage on a dataset or simulated drives")
    ev.add_argument("stage", choices=("detection", *EVAL_MODULES), help="what to evaluate")
    where = ev.add_mutually_exclusive_group()
    where.add_argument("--dataset", type=Path, help="a folder in CDnet layout (input/, groundtruth/, ROI.bmp, temporalROI.txt)")
    where.add_argument("--world", help="simulated drives on this world (bundled name, generated:N or TOML path)")
    where.add_argument("--video", type=Path, help="a video without ground truth: the fraction of frames with detections")
    ev.add_argument("--method", action="append", default=None, help="only these methods (repeatable)")
    ev.add_argument("--duration", type=_positive_float("--duration"), default=40.0, help="sim seconds per drive (--world)")
    ev.add_argument("--seed", type=int, default=0, help="seed of the simulated drive (--world)")
    ev.add_argument("--config", type=Path, action="append", default=None, metavar="FILE",
                    help="place, tracking and localize --world: config TOML over the defaults for the drive, [loop] place_hz and "
                         "[models] place_dwell_s, [track] (repeatable, layered)")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.add_argument("--data", type=Path, default=None, help="models: the dataset (its test split is scored)")
    ev.add_argument("--model", type=Path, default=None, help="models: the ONNX file (default models/STAGE.onnx)")
    from robot.learn.position import add_box_source

    add_box_source(ev)

    bench = sub.add_parser("bench", help="measure the kernels, the detection stage, each model and the per-frame perception on this machine")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--repeats", type=int, default=200, help="timed calls per entry (default 200)")
    bench.add_argument("--config", type=Path, action="append", default=None, help="config TOML ([models] dir and threads)")
    bench_sub = bench.add_subparsers(dest="bench_command", required=False, parser_class=_Parser)
    tasks = bench_sub.add_parser("tasks", help="per-task step costs for the simulation's cost model")
    tasks.add_argument("--world", default="office")
    tasks.add_argument("--duration", type=_positive_float("--duration"), default=30.0)
    tasks.add_argument("--seed", type=int, default=0)
    tasks.add_argument("--write", type=Path, default=None, help="write the cost model TOML here")
    tasks.add_argument("--json", action="store_true")

    import importlib

    from robot.commands import MODULES

    for name in MODULES:
        importlib.import_module(f"robot.commands.{name}").register(sub)
    return parser


def _configure_logging(debug: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _cmd_sim(args: argparse.Namespace) -> int:
    from robot.sim import FaultWindow, SimOptions, default_out_dir, run_sim, write_run

    options = SimOptions(
        world=args.world,
        duration_s=args.duration,
        seed=args.seed,
        out=args.out,
        device_speed=args.device_speed,
        realtime=args.realtime,
        charge=args.charge,
        config=args.config,
        faults=[FaultWindow.parse(f) for f in args.fault],
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    run = run_sim(options)
    out = args.out or default_out_dir(args.world)
    summary = write_run(run, out, plots=not args.no_plots)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(summary))
        print(f"run folder: {out}")
    if run.stop_reason in ("SIGTERM", "SIGHUP", "SIGINT"):
        import signal

        return 128 + int(getattr(signal, run.stop_reason))
    return 0


def format_table(summary: dict) -> str:  # type: ignore[type-arg]
    lat = summary["latency_ms"]
    loop = summary["loop"]
    rows = [
        ("world / seed", f"{summary['world']} / {summary['seed']}"),
        ("sim time / wall", f"{summary['duration_s']:.1f} s / {summary['wall_s']:.1f} s (x{summary['realtime_factor']})"),
        ("device speed", f"{summary['device_speed']['name']} (charge: {summary['charge']})"),
        ("distance / along tape", f"{summary['distance_m']:.2f} m / {summary['path_progress_m']:.2f} of {summary['path_length_m']:.2f} m"),
        ("path error mean / p95", f"{summary['path_error_m']['mean']} / {summary['path_error_m']['p95']} m"),
        ("collisions", str(summary["collisions"])),
        ("min clearance", f"{summary['min_clearance_m']} m"),
        ("goal reached", str(summary["goal_reached"])),
        ("overruns / jitter p99", f"{loop['overruns']} / {loop['jitter_ms_p99']} ms"),
        ("frame->command p99", f"{lat['frame_to_command_p99']} ms"),
        ("obstacle->stop max", f"{lat['obstacle_to_stop_max']} ms ({lat['obstacle_events']} events)"),
        ("safety stops", f"{summary['safety']['stops']} {summary['safety']['reasons']}"),
        ("ended by", summary["stop_reason"]),
    ]
    if (loc := summary.get("localize")) is not None:
        err = loc["position_err_m"]
        rows.insert(7, ("localization error", f"mean {err['mean']} / p95 {err['p95']} / final {err['final']} m"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"  {k:<{width}}  {v}" for k, v in rows)


def _cmd_eval(args: argparse.Namespace) -> int:
    if (args.boxes != "dataset" or args.detector is not None) and (args.stage != "position" or args.world):
        raise UsageError("`--boxes` and `--detector` apply to `robot eval position --data DIR` only "
                         "(a drive, --world, always takes the detector's boxes)")
    if args.config and not (args.stage in ("place", "tracking", "localize") and args.world):
        raise UsageError("`--config` applies to `robot eval place`, `tracking` and `localize` with `--world NAME` "
                         f"only; got it for `robot eval {args.stage}`"
                         + ("" if args.world else " without --world"))
    if args.stage in EVAL_MODULES:
        import importlib

        module = importlib.import_module(f"robot.eval.{args.stage}")
        result = module.evaluate(args)
        print(json.dumps(result, indent=2) if args.json else module.format_result(result))
        return 0
    if args.dataset is None and args.world is None and args.video is None:
        raise UsageError("`robot eval detection` needs --dataset DIR, --world NAME or --video FILE")
    if args.video is not None:
        from robot.eval.cdnet import METHODS, evaluate_video

        result = evaluate_video(args.video, methods=tuple(args.method) if args.method else METHODS)
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(f"{result['video']}: {result['frames']} frames ({result['size'][0]}x{result['size'][1]}), "
                  f"scored {result['scored_frames']}")
            print(f"  {'method':<16} {'frames with detections':>22} {'ms/frame':>9}")
            for name, row in result["methods"].items():
                print(f"  {name:<16} {row['detection_fraction']:>22.4f} {row['ms_per_frame']:>9.3f}")
        return 0
    if args.dataset is not None:
        from robot.eval.cdnet import METHODS, evaluate_cdnet

        result = evaluate_cdnet(args.dataset, methods=tuple(args.method) if args.method else METHODS)
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            print(f"{result['dataset']}: {result['frames']} frames, scored {result['scored_frames']}")
            print(f"  {'method':<16} {'precision':>9} {'recall':>7} {'F':>7} {'ms/frame':>9}")
            for name, row in result["methods"].items():
                print(f"  {name:<16} {row['precision']:>9.4f} {row['recall']:>7.4f} {row['f']:>7.4f} {row['ms_per_frame']:>9.3f}")
        return 0
    from robot.eval.sim_detection import evaluate_world, format_world_result

    result = evaluate_world(args.world, duration_s=args.duration, seed=args.seed)
    print(json.dumps(result, indent=2) if args.json else format_world_result(result))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    if args.bench_command is None:
        from robot.bench import bench_all
        from robot.bench_kernels import format_table as kernel_table

        if not 1 <= args.repeats <= 100000:
            raise UsageError(f"`--repeats` must be in [1, 100000]; got {args.repeats}")
        from robot.config import load_config

        cfg = load_config(args.config)
        models_dir = Path(cfg.models.dir) if cfg.models.dir else None
        result = bench_all(repeats=args.repeats, model_threads=cfg.models.threads, models_dir=models_dir,
                           camera_hz=cfg.loop.camera_hz, place_hz=cfg.loop.place_hz)
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            from robot.loop import pi4_note

            pi4 = result["pi4"]
            note = pi4_note(pi4["factor"], pi4["measured_on_pi4"])
            print(kernel_table(result))
            for name, row in result["models"].items():
                print(
                    f"model {name:<10} median {row['median_ms']} ms, p99 {row['p99_ms']} ms (1 thread); "
                    f"per frame {row['per_frame_ms']} ms, Pi 4 ~{row['pi4_ms_estimate']} ms ({note})"
                    + (f"; {row['per_frame_macs'] / 1e6:.3g} M MACs a frame, {row['gmac_s']} GMAC/s here"
                       if row.get("gmac_s") is not None else "")
                )
            p = result["perception"]
            print(
                f"per-frame perception: {p['total_ms']} ms of work here; on 3 cores {p['frame_ms']['cores_3']} ms, "
                f"Pi 4 ~{p['pi4_frame_ms_estimate']['cores_3']} ms ({note}; budget {p['budget_ms']:g} ms)"
                + (f"; not yet trained: {', '.join(p['missing_models'])}" if p["missing_models"] else "")
            )
            if "macs" in p:
                m = p["macs"]
                needs = (f"{m['budget_needs_peak_fraction']:.0%} of it" if m["budget_needs_peak_fraction"] is not None
                         else "more than all of it")
                how = ("this Pi 4 runs them" if pi4["measured_on_pi4"] else
                       f"the x{p['pi4_factor']:g} projection has a Pi 4 core run them")
                print(f"per-frame models: {m['per_frame_m']:g} M multiply-accumulates; {how} at {m['pi4_implied_gmac_s']} GMAC/s, "
                      f"{m['pi4_implied_peak_fraction']:.0%} of its peak {m['pi4_peak_gmac_s']:g}; "
                      f"the budget on 3 cores needs {needs}")
            if "place" in p:
                q = p["place"]
                needs = q["frame_with_place"].get("budget_needs_peak_fraction")
                print(f"the frame with the place job ({q['ms']} ms at {q['hz']:g} Hz, one frame in {q['frames_per_run']:g}): "
                      f"on 3 cores {q['frame_with_place']['frame_ms']['cores_3']} ms, "
                      f"Pi 4 ~{q['frame_with_place']['pi4_frame_ms_estimate']['cores_3']} ms"
                      + (f"; the budget needs {needs:.0%} of the peak" if needs is not None else ""))
            for size in ("320x240", "640x480"):
                row = result["kernels"][f"detect_{size}"]
                print(
                    f"detect_{size} (whole stage, 1 thread): median {row['median_ms']} ms, p99 {row['p99_ms']} ms, "
                    f"reference {row['reference_ms']} ms (x{row['speedup']}), Pi 4 ~{row['pi4_ms_estimate']} ms ({note})"
                )
        return 0
    from robot.bench import bench_tasks

    result = bench_tasks(world=args.world, duration_s=args.duration, seed=args.seed, write=args.write)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, row in result["tasks"].items():
            print(
                f"  {name:<10} loop {row['loop_ms']:.4f} ms (p99 {row['loop_p99_ms']:.4f})  "
                f"compute {row['compute_ms']:.4f} ms (p99 {row['compute_p99_ms']:.4f})  n={row['steps']}"
            )
        if args.write:
            print(f"cost model written to {args.write}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    _configure_logging(debug)
    try:
        args = build_parser().parse_args(argv)
        #: the command line as given (``robot train`` records it in the model card)
        args.argv = argv
        if args.command == "sim":
            return _cmd_sim(args)
        if args.command == "bench":
            return _cmd_bench(args)
        if args.command == "eval":
            return _cmd_eval(args)
        if hasattr(args, "func"):
            return int(args.func(args))
        raise UsageError(f"unknown command {args.command!r}")
    except UsageError as exc:
        if debug:
            raise
        print(f"robot: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("robot: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # stdout closed early (e.g. piped into head): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
