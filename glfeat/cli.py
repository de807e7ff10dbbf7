"""The ``glfeat`` command: ``extract``, ``serve``, ``eval``, ``train``, ``info``, ``export``."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import sys
from pathlib import Path


def _extract(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from . import GLFeat, preset
    from .allocator import retain_unless_disabled
    from .in_process import decode

    retain_unless_disabled()  # serve, eval and train apply it in their own entry points
    if args.threads:
        torch.set_num_threads(args.threads)
    model = GLFeat.from_pretrained(args.weights, device=args.device)
    config = preset(args.preset)
    options = {} if args.max_keypoints is None else {"max_keypoints": args.max_keypoints}
    if args.resize:
        options["resize"] = args.resize
    for path in args.images:
        try:
            rgb = decode(Path(path))
        except (OSError, ValueError):  # missing, a folder, unreadable, not an image
            print(f"error: cannot read an image from {path}", file=sys.stderr)
            return 2
        feats = model.extract(rgb, config=config, **options).numpy()
        summary = {"image": str(path), "size": feats.image_size, "keypoints": len(feats), "weights": model.weights_name}
        if args.out:
            out = Path(args.out)
            target = out / (Path(path).stem + ".npz") if len(args.images) > 1 or out.is_dir() else out
            target.parent.mkdir(parents=True, exist_ok=True)
            np.savez(
                target,
                keypoints=feats.keypoints,
                scores=feats.scores,
                descriptors=feats.descriptors,
                image_size=np.array(feats.image_size),
            )
            summary["out"] = str(target)
        print(json.dumps(summary))
    return 0


def _info(args: argparse.Namespace) -> int:
    from . import GLFeat, __version__, count_parameters

    model = GLFeat.from_pretrained(args.weights, device=args.device)
    print(
        json.dumps(
            {
                "version": __version__,
                "weights": model.weights_name,
                "device": str(model.device),
                "parameters": count_parameters(model),
                "gem": model.config.gem,
            }
        )
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from . import GLFeat
    from .onnx import INPUT_NAME, OUTPUT_NAMES, export_onnx

    model = GLFeat.from_pretrained(args.weights, device="cpu")
    try:
        path = export_onnx(model, args.out, opset=args.opset)
    except ImportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = {"out": str(path), "weights": model.weights_name, "opset": args.opset}
    print(json.dumps({**summary, "inputs": [INPUT_NAME], "outputs": list(OUTPUT_NAMES)}))
    return 0


#: Entry-point group through which other distributions add sub-commands (glfeat-service adds ``serve``), so that the
#: library never imports them.
COMMANDS_GROUP = "glfeat.commands"


def _plugin_commands() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=COMMANDS_GROUP)}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # sub-programs with their own parsers
    plugins = _plugin_commands()
    if argv and argv[0] in plugins:
        return plugins[argv[0]].load()(argv[1:]) or 0
    if argv and argv[0] == "serve":
        print(
            "error: `glfeat serve` comes with the service distribution: pip install ./service (glfeat-service)",
            file=sys.stderr,
        )
        return 2
    if argv and argv[0] == "eval":
        from .evaluation.__main__ import main as eval_main

        return eval_main(argv[1:]) or 0
    if argv and argv[0] == "train":
        from .training.__main__ import main as train_main

        return train_main(argv[1:]) or 0

    from .config import DEFAULT_OPSET, PRESETS

    ap = argparse.ArgumentParser(prog="glfeat", description="GLFeat local features")
    sub = ap.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("extract", help="keypoints and descriptors of images (JSON summary per image, optional .npz)")
    ex.add_argument("images", nargs="+", type=Path)
    ex.add_argument("--out", help="an .npz file (one image) or a folder")
    ex.add_argument("--max-keypoints", type=int, help="at most this many, best first (default: the preset's); 0: all")
    ex.add_argument("--preset", default="glfeat-n5000", choices=sorted(PRESETS))
    ex.add_argument("--resize", type=int, help="long edge in pixels before the network")
    for p in (ex, sub.add_parser("info", help="the loaded model")):
        p.add_argument("--weights", default="default", help="shipped name or checkpoint path")
        p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
        p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    export = sub.add_parser("export", help="the network for another runtime").add_subparsers(
        dest="format", required=True
    )
    onnx = export.add_parser("onnx", help="an ONNX file of the network up to its fusion levels (docs/onnx.md)")
    onnx.add_argument("out", type=Path, help="the .onnx file to write")
    onnx.add_argument("--weights", default="default", help="shipped name or checkpoint path")
    onnx.add_argument("--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset (default {DEFAULT_OPSET})")
    sub.add_parser("serve", help="run the HTTP service (see `glfeat serve --help`)")
    sub.add_parser("eval", help="HPatches / pose evaluation (see `glfeat eval --help`)")
    sub.add_parser("train", help="train with the paper's scheme (see `glfeat train --help`)")
    args = ap.parse_args(argv)
    from .model import WeightsNotFoundError

    try:
        return {"extract": _extract, "info": _info, "export": _export}[args.command](args)
    except WeightsNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
