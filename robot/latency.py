"""A model's latency measured in a process of its own: ``python -m robot.latency MODEL.onnx``.

The robot runs its models in a process that never imports PyTorch; a training process has
it loaded and has just used it, and onnxruntime runs slower there: the committed detector,
one thread, in eight alternating pairs of fresh processes (five rounds of ten runs each),
median 4.4 ms with PyTorch imported and used against 3.4 ms without, slower in seven of the
eight pairs. So a model card's ``latency_ms`` (:func:`robot.learn.common.finish_card`) is
measured by this module in a fresh interpreter, which loads numpy and onnxruntime only.
Prints JSON: ``{"threads_N": {"median": ms, "p99": ms}, ..., "torch_loaded": false}``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: the defaults: rounds interleaving the thread counts, timed runs per count and round, pause between rounds (s)
ROUNDS = 5
RUNS_PER_ROUND = 10
PAUSE_S = 0.5


def measure(path: Path, *, threads: Sequence[int], rounds: int, per_round: int, pause_s: float) -> dict[str, Any]:
    """:func:`robot.inference.latency_rounds` of ``path`` (its card beside it) at each thread count."""
    from robot.inference import OnnxModel, latency_rounds, read_card

    card = read_card(path)
    timings = {n: (OnnxModel(path, threads=n, card=card), 1) for n in threads}
    measured = latency_rounds(timings, rounds=rounds, per_round=per_round, pause_s=pause_s)
    return {**{f"threads_{n}": figures for n, figures in measured.items()}, "torch_loaded": "torch" in sys.modules}


def measure_in_subprocess(path: Path, *, threads: Sequence[int], rounds: int, per_round: int,
                          pause_s: float, timeout_s: float = 600.0) -> dict[str, Any]:
    """:func:`measure` run by ``python -m robot.latency`` in a fresh interpreter."""
    argv = [sys.executable, "-m", "robot.latency", str(path), "--threads", ",".join(map(str, threads)),
            "--rounds", str(rounds), "--runs-per-round", str(per_round), "--pause-s", str(pause_s)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, check=False)
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()[-1:] or ["no message"]
        raise RuntimeError(f"{path}: measuring its latency in a separate process failed (exit {done.returncode}): {tail[0]}")
    return json.loads(done.stdout)


def _threads(text: str) -> list[int]:
    try:
        values = [int(part) for part in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--threads must be comma-separated integers >= 1; got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"--threads must be comma-separated integers >= 1; got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m robot.latency", description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path, help="an .onnx file with its model card beside it")
    p.add_argument("--threads", type=_threads, default=[1, 3], help="onnxruntime thread counts (default 1,3)")
    p.add_argument("--rounds", type=int, default=ROUNDS, help=f"rounds interleaving the thread counts (default {ROUNDS})")
    p.add_argument("--runs-per-round", type=int, default=RUNS_PER_ROUND,
                   help=f"timed runs per thread count and round (default {RUNS_PER_ROUND})")
    p.add_argument("--pause-s", type=float, default=PAUSE_S, help=f"pause between rounds, s (default {PAUSE_S})")
    args = p.parse_args(argv)
    print(json.dumps(measure(args.model, threads=args.threads, rounds=args.rounds, per_round=args.runs_per_round,
                             pause_s=args.pause_s)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
