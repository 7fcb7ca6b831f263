"""``robot train MODEL --data DIR --out FILE``: train one of the five models, export it to ONNX
with its card; ``robot train all --data DIR`` regenerates every committed model.

Each model lives in ``robot.learn.<MODEL>`` with ``add_arguments(parser)`` (its own flags) and
``train(args) -> dict`` (writes ``args.out`` and its card, returns the card's metrics).
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

#: the models, in the order ``robot train all`` trains them
MODELS: tuple[str, ...] = ("place", "classifier", "segment", "position", "detector")


def _common(p: argparse.ArgumentParser, model: str) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder (robot dataset, or real images: docs/models.md)")
    p.add_argument("--out", type=Path, default=Path("models") / f"{model}.onnx", help=f"model file (default models/{model}.onnx)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--threads", type=int, default=2, help="PyTorch threads (default 2)")
    p.add_argument("--json", action="store_true", help="print the card's metrics as JSON")


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("train", help="train a model and export it to ONNX with its card (needs the train extra)")
    models = p.add_subparsers(dest="model", required=True, parser_class=type(p))
    for model in MODELS:
        mp = models.add_parser(model, help=f"train the {model} model")
        _common(mp, model)
        importlib.import_module(f"robot.learn.{model}").add_arguments(mp)
        mp.set_defaults(func=run)
    every = models.add_parser("all", help="regenerate every committed model from one rendered dataset")
    every.add_argument("--data", type=Path, required=True, help="a dataset written by robot dataset")
    every.add_argument("--models-dir", type=Path, default=Path("models"), help="where to write them (default models/)")
    every.add_argument("--seed", type=int, default=0)
    every.add_argument("--threads", type=int, default=2)
    every.add_argument("--json", action="store_true")
    every.set_defaults(func=run_all)


def run(args: argparse.Namespace) -> int:
    metrics = importlib.import_module(f"robot.learn.{args.model}").train(args)
    print(json.dumps(metrics, indent=2) if args.json else f"{args.model}: wrote {args.out} ({_brief(metrics)})")
    return 0


def run_all(args: argparse.Namespace) -> int:
    results = {}
    for model in MODELS:
        module = importlib.import_module(f"robot.learn.{model}")
        parser = argparse.ArgumentParser()
        _common(parser, model)
        module.add_arguments(parser)
        sub_args = parser.parse_args(
            ["--data", str(args.data), "--out", str(args.models_dir / f"{model}.onnx"),
             "--seed", str(args.seed), "--threads", str(args.threads)]
        )
        sub_args.model = model
        results[model] = module.train(sub_args)
        if not args.json:
            print(f"{model}: wrote {sub_args.out} ({_brief(results[model])})")
    if args.json:
        print(json.dumps(results, indent=2))
    return 0


def _brief(metrics: dict) -> str:  # type: ignore[type-arg]
    shown = [f"{k} {v:.4g}" for k, v in metrics.items() if isinstance(v, int | float)][:4]
    return ", ".join(shown) or "done"
